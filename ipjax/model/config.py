"""Sizes of the geometric pathway (VGGT-style), shared by the Flax model and the PyTorch reference.

Pure Python (no jax, no torch) so that `convert/` and the configs can import it anywhere.
`GeometryConfig()` is VGGT-1B; `GeometryConfig.tiny()` is the test size.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping

# Qwen3-VL-4B decoder layers whose KV the fusion reads (paper section 4.2); the KV precompute, the VLM
# in the loop and the configs all default to these.
FUSED_VLM_LAYERS = (8, 15, 23, 35)


@dataclasses.dataclass(frozen=True)
class GeometryConfig:
  """Shape of the VGGT-style geometric transformer and its heads.

  Defaults are VGGT-1B (facebook/VGGT-1B). Head dims must be divisible by 4: the 2D RoPE rotates
  two halves (y, x) with rotate-half inside each.
  """

  img_size: int = 518  # the DINOv2 pos-embed grid is img_size // patch_size per side (37 for 518 / 14)
  patch_size: int = 14
  embed_dim: int = 1024
  # DINOv2 ViT-L/14 with registers (the patch embedder).
  dino_depth: int = 24
  dino_heads: int = 16
  dino_mlp_ratio: float = 4.0
  dino_registers: int = 4
  # Aggregator: `depth` frame blocks alternating with `depth` global blocks.
  depth: int = 24
  num_heads: int = 16
  mlp_ratio: float = 4.0
  num_register_tokens: int = 4
  rope_base: float = 100.0
  layerscale_init: float = 0.01
  # Aggregator outputs the DPT heads read; the camera head reads the last block's output.
  dpt_layers: tuple[int, ...] = (4, 11, 17, 23)
  # Camera head: a trunk of blocks at 2 * embed_dim over the frames' camera tokens.
  camera_trunk_depth: int = 4
  camera_heads: int = 16
  camera_iters: int = 4
  # DPT heads.
  dpt_features: int = 256
  dpt_out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
  # Which heads exist (the track head is never built: I-Perceive does not use it).
  camera_head: bool = True
  depth_head: bool = True
  point_head: bool = True

  def __post_init__(self):
    if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
      raise ValueError(f"embed_dim {self.embed_dim} / num_heads {self.num_heads} must give a head dim divisible by 4")
    if len(self.dpt_layers) != 4 or len(self.dpt_out_channels) != 4:
      raise ValueError("the DPT head reads exactly 4 aggregator layers with 4 output widths")
    if max(self.dpt_layers) >= self.depth or min(self.dpt_layers) < 0:
      raise ValueError(f"dpt_layers {self.dpt_layers} must lie in [0, depth={self.depth})")

  @property
  def patch_grid(self) -> int:
    """Side of the square grid DINOv2's learned position embedding is stored at."""
    return self.img_size // self.patch_size

  @property
  def patch_start_idx(self) -> int:
    """Index of the first patch token in a frame: after 1 camera token and the register tokens."""
    return 1 + self.num_register_tokens

  @property
  def kept_layers(self) -> tuple[int, ...]:
    """Aggregator layers whose outputs the heads read (DPT levels, then the last for the camera)."""
    return tuple(sorted(set(self.dpt_layers) | {self.depth - 1}))

  @classmethod
  def tiny(cls, **overrides) -> "GeometryConfig":
    """A few-layer, narrow model that keeps every structural feature of VGGT-1B (for tests)."""
    base = dict(
        img_size=518, patch_size=14, embed_dim=32, dino_depth=2, dino_heads=2, depth=4, num_heads=2,
        dpt_layers=(0, 1, 2, 3), camera_trunk_depth=2, camera_heads=2, dpt_features=16,
        dpt_out_channels=(8, 16, 32, 32),
    )
    base.update(overrides)
    return cls(**base)


@dataclasses.dataclass(frozen=True)
class IPerceiveConfig:
  """The I-Perceive model: the geometric pathway plus semantic tokens, a latent target frame,
  cross-pathway fusion with the VLM's KV, and the semantic heads (paper section 4, appendix C).

  Defaults are the paper's model on VGGT-1B and Qwen3-VL-4B; `IPerceiveConfig.tiny()` for tests.
  """

  geometry: GeometryConfig = GeometryConfig()
  # Semantic tokens on the patch grid, one per `semantic_pool` x `semantic_pool` patches (1 = paper).
  semantic_pool: int = 1
  # Fusion: geometric layer fusion_layers[j] reads the KV of VLM layer vlm_layers[j].
  fusion_layers: tuple[int, ...] = (0, 5, 12, 18)
  vlm_layers: tuple[int, ...] = FUSED_VLM_LAYERS
  vlm_kv_heads: int = 8
  vlm_head_dim: int = 128
  fusion_query_heads: int | None = None  # None: one query head per KV head; a multiple of kv heads for GQA
  fusion: str = "cross_attention"  # or "linear" (the paper's ablation)
  fusion_rope_base_2d: float = 100.0  # observed frames: 2D rotary on queries and keys (patch-grid units)
  fusion_rope_base_1d: float = 10000.0  # target frame: 1D rotary on the instruction keys
  # Heads.
  grounding_head: bool = True
  mask_head: bool = True
  # Switches beyond the paper (off in the paper's model; README "Learning checks" has their ablations).
  # The observed frames' semantic tokens also read the instruction KV (after their image KV, through
  # the same fusion layer the target frame uses), so words can be matched to image content per patch.
  observed_read_text: bool = False
  # The target frame's camera token is given the grounding result before the camera head: the
  # heatmap-weighted predicted 3D point of the target over the observed frames (weighted by their
  # visibility), its visibility, and the start frame's 2D point. Gradient-stopped: the grounding and
  # point heads learn from their own losses; the pose reads them as inputs.
  target_grounding: bool = False
  # The target camera is turned about its own centre to look at that same grounded 3D point (the point
  # head's, weighted by the heatmap) when the grounding heads see the target in some observed frame
  # (visibility > 0.5): the view templates all look at the object, and a small model regresses where
  # to stand far sooner than where to look. Rotation gradients then reach the pose through its centre.
  # (target_stand and target_aim_always below change where it stands and when it turns.)
  target_aim: bool = False
  # With target_aim, where the turned camera stands: "camera_head" (its predicted centre; the point is then the
  # start frame's) or "start" (the start camera's centre, moved `target_approach` of the way toward the
  # point; the point is the start frame's when it sees the target, else the frame's that sees it best). A sight
  # line the start camera has to the target is free space, so a camera on it does not collide; the tiny
  # model's regressed centre (an average over the templates' directions) often does, and stands behind the
  # start. "start" with approach 0 and `target_aim_always` is the box-aware "face the target" baseline with the
  # model's own grounding in place of the box.
  target_stand: str = "camera_head"
  target_approach: float = 0.0
  # With target_aim, turn the camera even where no observed frame's visibility passes 0.5: toward the point of
  # the frame that sees the target best. Where the start frame does not see the target the camera head's own
  # rotation is no better than a guess, and the grounded point, when a context frame shows the target, is.
  target_aim_always: bool = False
  # K target-pose hypotheses with scores (1 = the paper's single pose). K > 1: the camera head runs over the
  # observed frames and K copies of the target frame's camera token, each plus its own learned
  # `hypothesis_token`, so the head's trunk and refinement give K target poses (the copies see each other in
  # the trunk's attention across frames); `hypothesis_score`, a linear map of the target's normalised camera
  # token, gives one logit per hypothesis. Trained best-of-K (ipjax/losses.py `hypotheses_camera_loss`):
  # an instruction such as "look at the sofa" has several good views, and one regressed pose averages them.
  # The highest-scoring hypothesis is the model's pose (`pose_enc`, `target_pose_enc`). With target_aim every
  # hypothesis is turned to the grounded point about its own centre, so they differ in where they stand;
  # target_stand="start" puts every hypothesis at one centre, looking at one point, and is refused.
  target_hypotheses: int = 1

  def __post_init__(self):
    if len(self.fusion_layers) != len(self.vlm_layers):
      raise ValueError(f"fusion_layers {self.fusion_layers} and vlm_layers {self.vlm_layers} must have the same length")
    if any(not 0 <= i < self.geometry.depth for i in self.fusion_layers) or len(set(self.fusion_layers)) != len(self.fusion_layers):
      raise ValueError(f"fusion_layers {self.fusion_layers} must be distinct layers in [0, {self.geometry.depth})")
    if self.fusion not in ("cross_attention", "linear"):
      raise ValueError(f"fusion must be 'cross_attention' or 'linear', got {self.fusion!r}")
    if self.query_heads % self.vlm_kv_heads:
      raise ValueError(f"fusion_query_heads {self.query_heads} must be a multiple of vlm_kv_heads {self.vlm_kv_heads}")
    if self.target_grounding and not (self.grounding_head and self.geometry.point_head and self.geometry.camera_head):
      raise ValueError("target_grounding needs the grounding head, the point head and the camera head")
    if self.target_aim and not (self.grounding_head and self.geometry.point_head and self.geometry.camera_head):
      raise ValueError("target_aim needs the grounding head, the point head and the camera head")
    if self.target_stand not in ("camera_head", "start"):
      raise ValueError(f"target_stand must be 'camera_head' or 'start', got {self.target_stand!r}")
    if (self.target_stand != "camera_head" or self.target_aim_always) and not self.target_aim:
      raise ValueError("target_stand and target_aim_always need target_aim")
    if not 0.0 <= self.target_approach < 1.0 or (self.target_approach and self.target_stand != "start"):
      raise ValueError(f"target_approach {self.target_approach} must be in [0, 1) and needs target_stand='start'")
    if isinstance(self.target_hypotheses, bool) or not isinstance(self.target_hypotheses, int) \
        or self.target_hypotheses < 1:
      raise ValueError(f"target_hypotheses must be an integer >= 1, got {self.target_hypotheses!r}")
    if self.target_hypotheses > 1 and not self.geometry.camera_head:
      raise ValueError("target_hypotheses > 1 needs the camera head (the hypotheses are its target poses)")
    if self.target_hypotheses > 1 and self.target_aim and self.target_stand == "start":
      raise ValueError("target_hypotheses > 1 needs target_stand='camera_head': with 'start' every hypothesis "
                       "stands at the same centre and looks at the same point, so all K would be one pose")
    if self.vlm_head_dim % 4 or self.semantic_pool < 1:
      raise ValueError("vlm_head_dim must be divisible by 4 and semantic_pool >= 1")

  @property
  def query_heads(self) -> int:
    return self.fusion_query_heads or self.vlm_kv_heads

  @classmethod
  def tiny(cls, **overrides) -> "IPerceiveConfig":
    base = dict(geometry=GeometryConfig.tiny(), fusion_layers=(0, 2), vlm_layers=(8, 35), vlm_kv_heads=2,
                vlm_head_dim=16)
    base.update(overrides)
    return cls(**base)


def to_dict(cfg) -> dict:
  """A config dataclass as plain values for JSON: nested configs become dicts, tuples stay sequences."""
  if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
    raise TypeError(f"to_dict takes a config dataclass instance, got {type(cfg).__name__}")
  return dataclasses.asdict(cfg)


def from_dict(cls: type, data: Mapping):
  """Inverse of `to_dict`: rebuilds `cls` (and nested configs) from plain values, lists back to tuples.

  Fields absent from `data` take their defaults (files written before a field existed still load);
  unknown fields are an error, so a typo or a file of another model does not pass silently.
  """
  if not isinstance(data, Mapping):
    raise ValueError(f"{cls.__name__}: expected a mapping of fields, got {type(data).__name__}")
  hints = typing.get_type_hints(cls)
  names = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(data) - names)
  if unknown:
    raise ValueError(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}")
  kwargs = {}
  for name, value in data.items():
    kind = hints[name]
    if dataclasses.is_dataclass(kind):
      value = from_dict(kind, value)
    elif isinstance(value, list):
      value = tuple(value)
    kwargs[name] = value
  return cls(**kwargs)
