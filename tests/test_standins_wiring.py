"""The main command builds both stand-ins and uses them (ipjax/train.py `resolve_builtin_paths`,
`ensure_builtin_data`): the VLM becomes the semantics stand-in and the data reads its own KV, the model
starts from the geometry stand-in through `init.vggt_checkpoint`, and an oracle KV is made on request."""

import json
import os

import numpy as np
import pytest

from configs.pretrain import get_config
from ipjax import train as T
from ipjax import builtin_data
from ipjax.checkpoint import load_params
from ipjax.data.kv_store import KVStore

pytestmark = pytest.mark.slow  # builds both smoke stand-ins (each compiles a train step)


def smoke_with_standins(tmp_path):
  c = get_config("smoke")
  c.standin.vlm = c.standin.geometry = True
  c.vlm_standin.out = str(tmp_path / "vlm_standin")
  c.geometry_standin.out = str(tmp_path / "geometry_standin")
  c.data.sources = [dict(path=c.synthetic.dir, weight=1.0, kv=str(tmp_path / "kv"))]
  return c


def test_paths_resolve_once_on_every_process(tmp_path):
  c = smoke_with_standins(tmp_path)
  c.oracle_kv = "image"
  base = builtin_data.resolve_builtin_paths(c)
  assert base == [str(tmp_path / "kv") + builtin_data.STANDIN_KV_SUFFIX]
  assert c.data.sources[0]["kv"] == builtin_data.oracle_kv_dir(base[0], "image")
  assert c.vlm.path == c.vlm_standin.out
  assert c.init.vggt_checkpoint == os.path.join(c.geometry_standin.out, "orbax")
  assert builtin_data.resolve_builtin_paths(c) == base and c.data.sources[0]["kv"] == builtin_data.oracle_kv_dir(base[0], "image")
  plain = get_config("smoke")
  assert builtin_data.resolve_builtin_paths(plain) == [plain.data.sources[0]["kv"]] and plain.vlm.path == "data/tiny_vlm"


def test_main_command_builds_and_uses_both_standins(tmp_path):
  c = smoke_with_standins(tmp_path)
  builtin_data.ensure_builtin_data(c)
  kv_dir = c.data.sources[0]["kv"]
  with open(os.path.join(kv_dir, "kv_manifest.json")) as f:
    manifest = json.load(f)
  with open(os.path.join(c.vlm_standin.out, "config.json")) as f:
    assert manifest["vlm_num_layers"] == json.load(f)["text_config"]["num_hidden_layers"]
  assert len(KVStore(kv_dir)) > 0
  run = T.build(c, str(tmp_path / "run"))
  standin = {".".join(k): v for k, v in load_params(c.init.vggt_checkpoint).items()}
  params = {**run.state["params"], **run.frozen}
  shared = [k for k in standin if k in params]
  assert len(shared) == len(standin) and any(k.startswith("aggregator.") for k in shared)
  for k in shared:
    np.testing.assert_array_equal(np.asarray(params[k]), np.asarray(standin[k]), err_msg=k)
