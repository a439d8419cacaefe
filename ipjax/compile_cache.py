"""Compile once: JAX's persistent compilation cache for the command-line tools, and a live line while compiling.

    from ipjax import compile_cache
    compile_cache.add_arguments(parser)                # --compile-cache DIR, --no-compile-cache
    compile_cache.enable(a.compile_cache, a.no_compile_cache)   # first thing in main, before any jit

`python -m ipjax.predict`, `ipjax.evaluate`, `ipjax.closed_loop` and `ipjax.train` call `enable` first, so a
program compiled once (the model's forward at one input shape, a training step) is read back from disk by
every later process on this machine instead of being compiled again. The folder, in order:

  1. `--compile-cache DIR` (`--compile_cache=DIR` for ipjax.train), when given;
  2. a cache the environment already configured (`JAX_COMPILATION_CACHE_DIR`, or
     `jax.config.update("jax_compilation_cache_dir", ...)` before main): kept as it is;
  3. `$IPJAX_COMPILE_CACHE`;
  4. `~/.cache/ipjax/jax` (DEFAULT_FOLDER).

`--no-compile-cache` (`--no_compile_cache`) turns it off. What jax 0.10.2 does (jax/_src/compilation_cache.py,
compiler.py): CPU executables are cached as GPU and TPU ones are; an entry is keyed by the program, its
compile options, the devices and the jax / jaxlib versions, so another jax or other XLA flags simply miss;
only programs that took at least `jax_persistent_cache_min_compile_time_secs` to compile (jax's default 1 s,
kept unless the environment sets it, as `jax_persistent_cache_min_entry_size_bytes`) are written. The folder
is read when the first program is compiled with a folder set and cannot be changed after that, so `enable`
must run before the first compile whose result should be kept (programs compiled before any folder was set
are just not cached). The cache is trusted code: do not point it at a folder others can write.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable

ENV = "IPJAX_COMPILE_CACHE"
DEFAULT_FOLDER = os.path.join("~", ".cache", "ipjax", "jax")
# jax.monitoring events of the persistent cache (jax/_src/compiler.py): one per program looked up.
HIT_EVENT = "/jax/compilation_cache/cache_hits"
MISS_EVENT = "/jax/compilation_cache/cache_misses"
_events = {HIT_EVENT: 0, MISS_EVENT: 0}
_listening = False


def add_arguments(p: argparse.ArgumentParser) -> None:
  """The two flags of every command-line tool that compiles (argparse)."""
  p.add_argument("--compile-cache", default=None, metavar="DIR",
                 help=f"folder of the persistent compilation cache (default: JAX_COMPILATION_CACHE_DIR when set, "
                      f"else ${ENV}, else {DEFAULT_FOLDER}): programs compiled once load from it next time")
  p.add_argument("--no-compile-cache", action="store_true", help="compile without the persistent cache")


def default_folder() -> str:
  """$IPJAX_COMPILE_CACHE, else ~/.cache/ipjax/jax (expanded)."""
  return os.path.expanduser(os.environ.get(ENV) or DEFAULT_FOLDER)


def enable(path: str | None = None, disabled: bool = False) -> str | None:
  """Turn JAX's persistent compilation cache on (the module docstring gives the folder's order); returns the
  folder in use, None when off (`disabled`, or a folder that cannot be created: said on stderr, and the
  command goes on compiling without a cache)."""
  import jax
  _listen()
  if disabled:
    jax.config.update("jax_enable_compilation_cache", False)
    return None
  if path is None and jax.config.jax_compilation_cache_dir:  # the environment's own cache: keep it
    return folder()
  target = os.path.abspath(os.path.expanduser(path)) if path else default_folder()
  try:
    os.makedirs(target, exist_ok=True)
  except OSError as e:
    print(f"warning: compile cache {target}: cannot create it ({e.strerror or e}); compiling without it",
          file=sys.stderr)
    return None
  jax.config.update("jax_compilation_cache_dir", target)
  return target


def folder() -> str | None:
  """The persistent cache's folder now, None when there is none or it is turned off."""
  import jax
  if not jax.config.jax_enable_compilation_cache:
    return None
  return jax.config.jax_compilation_cache_dir or None


def _listen() -> None:
  """Count the cache's hits and misses (jax.monitoring), once per process."""
  global _listening
  if _listening:
    return
  import jax

  def on_event(name: str, **_) -> None:
    if name in _events:
      _events[name] += 1

  jax.monitoring.register_event_listener(on_event)
  _listening = True


def lookups() -> tuple[int, int]:
  """(hits, misses) of the persistent cache in this process so far (counted from the first `enable` or
  `Compiling`)."""
  _listen()
  return _events[HIT_EVENT], _events[MISS_EVENT]


class Ticker:
  """A live line while something slow runs: on a terminal `  / 12 s  <text>` rewritten every `interval`
  seconds from a thread (a spinner and the seconds so far), erased at the end; anywhere else (a pipe, a log
  file) a plain line through `log` every `every` seconds instead, so logs hold no carriage returns. `log`
  None says nothing at all (quiet).

  stream: where the live line goes (default: sys.stderr when entered).
  """

  SPINNER = "|/-\\"  # ASCII: any terminal encoding can show it

  def __init__(self, text: str, log: Callable[[str], None] | None, stream=None, interval: float = 0.25,
               every: float = 15.0):
    self.text, self.log, self.stream, self.interval, self.every = text, log, stream, interval, every
    self._stop = threading.Event()
    self._thread: threading.Thread | None = None
    self.seconds = 0.0

  def _live(self) -> bool:
    isatty = getattr(self.stream, "isatty", None)
    return bool(isatty and isatty())

  def _run(self) -> None:
    live, spin, said = self._live(), itertools.cycle(self.SPINNER), 0.0
    while not self._stop.wait(self.interval if live else min(self.interval * 4, self.every)):
      elapsed = time.perf_counter() - self.t0
      if live:  # cut to the terminal's width: a wrapped line could not be rewritten in place
        line = f"  {next(spin)} {elapsed:4.0f} s  {self.text}"[:shutil.get_terminal_size().columns - 1]
        self.stream.write(f"\r{line}\033[K")
        self.stream.flush()
      elif elapsed - said >= self.every:
        said = elapsed
        self.log(f"{self.text}: {elapsed:.0f} s so far")

  def __enter__(self) -> "Ticker":
    self.t0 = time.perf_counter()
    if self.log is not None:
      self.stream = self.stream or sys.stderr
      self._thread = threading.Thread(target=self._run, daemon=True)
      self._thread.start()
    return self

  def __exit__(self, *_) -> None:
    self.seconds = time.perf_counter() - self.t0
    if self._thread is not None:
      self._stop.set()
      self._thread.join()
      if self._live():
        self.stream.write("\r\033[K")  # the caller's next line replaces the live one
        self.stream.flush()


class Compiling:
  """`with Compiling(what, log) as c: ...compile...` says what is compiled and where it is cached, keeps a
  `Ticker` going meanwhile, and at the end whether the program was compiled (and written to the cache for
  next time) or loaded from the cache; `c.seconds` and `c.loaded` after it. log None: quiet.

  what: e.g. "the geometric model for 2 frames of 518x392 px"."""

  def __init__(self, what: str, log: Callable[[str], None] | None, stream=None, interval: float = 0.25):
    self.what, self.log, self.folder = what, log, folder()
    note = f"cached in {self.folder} for next time" if self.folder else "no compile cache"
    self.ticker = Ticker(f"compiling {what} ({note})", log, stream, interval)
    self.seconds, self.loaded = 0.0, False
    self._note = note

  def __enter__(self) -> "Compiling":
    self._before = lookups()
    if self.log is not None:
      self.log(f"compiling {self.what} ({self._note}; an XLA 'slow_operation_alarm ... Very slow compile?' "
               "line meanwhile is only its timer) ...")
    self.ticker.__enter__()
    return self

  def __exit__(self, exc_type, *rest) -> None:
    import jax
    self.ticker.__exit__(exc_type, *rest)
    self.seconds = self.ticker.seconds
    hits, misses = (a - b for a, b in zip(lookups(), self._before))
    self.loaded = hits > 0 and misses == 0
    if exc_type is not None or self.log is None:
      return
    if self.loaded:
      self.log(f"loaded the compiled program from the compile cache {self.folder} in {self.seconds:.1f} s")
    elif self.folder and self.seconds >= jax.config.jax_persistent_cache_min_compile_time_secs:
      self.log(f"compiled in {self.seconds:.1f} s, saved to the compile cache {self.folder}: the next run "
               "loads it")
    else:
      self.log(f"compiled in {self.seconds:.1f} s")
