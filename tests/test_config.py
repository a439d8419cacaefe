import pytest

from ipjax.model.config import GeometryConfig


def test_default_is_vggt_1b():
  cfg = GeometryConfig()
  assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.patch_grid, cfg.patch_start_idx) == (1024, 24, 16, 37, 5)
  assert cfg.kept_layers == (4, 11, 17, 23)


def test_bad_sizes_rejected():
  with pytest.raises(ValueError, match="head dim"):
    GeometryConfig(embed_dim=30, num_heads=2)
  with pytest.raises(ValueError, match="dpt_layers"):
    GeometryConfig.tiny(dpt_layers=(0, 1, 2, 9))
