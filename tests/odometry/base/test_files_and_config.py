"""The base layer's file writing, typed configs, error names and trajectory figures."""

import json
import math

import numpy as np
import pytest
from pydantic import Field

from odometry.base.config import YamlConfig
from odometry.base.errors import ConfigError, DataError
from odometry.base.files import write_json
from odometry.base.geometry import yaw_pose
from odometry.base.trajectory_metrics import ate, kitti_segment_error, trajectory_figures


def test_json_is_strict_and_converts_numpy(tmp_path):
    path = tmp_path / "f.json"
    write_json(path, {"nan": float("nan"), "inf": np.float32("inf"), "n": np.int64(3), "a": np.arange(3.0), 4: (1, 2)})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"nan": None, "inf": None, "n": 3, "a": [0.0, 1.0, 2.0], "4": [1, 2]}
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]  # written through a temporary file, renamed


def test_a_failed_json_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "f.json"
    write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json(path, {"a": object()})
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


class Inner(YamlConfig):
    kind = "inner config"
    size: float = Field(0.5, gt=0, description="a size")


class Outer(YamlConfig):
    kind = "outer config"
    inner: Inner = Field(default_factory=Inner, description="the inner part")
    name: str = Field("x", description="a name")


def test_yaml_round_trip_with_comments_and_sections(tmp_path):
    config = Outer(inner=Inner(size=2.0), name="y")
    path = tmp_path / "c.yaml"
    path.write_text(config.to_yaml())
    text = path.read_text()
    assert "# the inner part\ninner:\n  # a size\n  size: 2.0" in text
    assert Outer.from_yaml(path) == config
    assert Inner.from_yaml(path, section="inner") == Inner(size=2.0)
    with pytest.raises(ConfigError, match="no 'missing' section"):
        Inner.from_yaml(path, section="missing")
    path.write_text("inner:\n  size: -1\n")
    with pytest.raises(ConfigError, match="invalid outer config") as err:
        Outer.from_yaml(path)
    assert err.value.path == str(path)


def test_loopclosure_errors_are_the_base_classes():
    import loopclosure.errors as public
    import odometry.base.errors as home

    for name in public.__all__:
        assert getattr(public, name) is getattr(home, name)
    assert issubclass(public.MapFileError, DataError)


def test_trajectory_figures_are_ate_and_kitti_under_one_set_of_names():
    angles = np.linspace(0.0, 1.5 * np.pi, 400)  # an arc of 60 m radius, 280 m long
    gt = np.stack([yaw_pose(a, [60.0 * np.sin(a), 60.0 * (1.0 - np.cos(a)), 0.0]) for a in angles])
    est = gt.copy()
    est[:, 1, 3] += np.linspace(0.0, 3.0, len(gt))
    figures = trajectory_figures(gt, est)
    reference, kitti = ate(gt, est, "se3"), kitti_segment_error(gt, est)
    assert figures["ate_rmse_m"] == reference["rmse"] and figures["ate_max_m"] == reference["max"]
    assert figures["ate_mean_m"] == reference["mean"] and figures["ate_median_m"] == reference["median"]
    assert figures["ate_rotation_rmse_deg"] == reference["rotation_rmse_deg"]
    assert figures["kitti_t_pct"] == kitti["t_pct"] and figures["kitti_segments"] == kitti["segments"] > 0
    assert figures["kitti_r_deg_per_100m"] == kitti["r_deg_per_100m"]
    short = trajectory_figures(gt[:80], est[:80])  # 56 m: no KITTI segment
    assert short["kitti_segments"] == 0 and math.isnan(short["kitti_t_pct"])
