"""Helpers of the scripts under bench/ that compute a figure, against closed forms."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("true_min", [-0.12, -0.031, 0.0, 0.047, 0.09])
def test_inflate_parabola_minimum_is_exact_on_a_parabola(true_min):
    inflate = _module("inflate")
    d = np.asarray(inflate.RUN_OFFSETS)
    values = 3.0 * (d - true_min) ** 2 + 0.5
    assert inflate.parabola_minimum(d, values) == pytest.approx(true_min, abs=1e-12)


def test_inflate_parabola_minimum_at_the_grid_end():
    inflate = _module("inflate")
    d = np.asarray(inflate.RUN_OFFSETS)
    assert inflate.parabola_minimum(d, d) == d[0]  # rising: the lowest end, no extrapolation
    assert inflate.parabola_minimum(d, -d) == d[-1]


def _toy_hand(toy_hand_folder):
    from dhmlite.io.hand_model import load_hand_model

    return load_hand_model(toy_hand_folder)


def test_pose_shape_shared_shift_is_the_root_shift_in_the_wrist_frame(toy_hand_folder):
    """Every frame's wrist moved by the same world vector c: each vertex moves by c, so
    vertex = |c|, the shared part is R_wrist^T c (length |c|), nothing is left to spread
    and the wrist does not turn."""
    import torch

    from dhmlite.rig.kinematics import forward_kinematics, quaternion_to_matrix

    pose_shape = _module("pose_shape")
    hand = _toy_hand(toy_hand_folder)
    g = torch.Generator().manual_seed(0)
    n, J = 5, hand.n_joints
    axis = torch.randn(n, J, 3, generator=g, dtype=torch.float64) * 0.3
    q = torch.cat([torch.ones(n, J, 1, dtype=torch.float64), axis / 2], -1)
    q = q / q.norm(dim=-1, keepdim=True)
    root = torch.randn(n, 3, generator=g, dtype=torch.float64) * 10
    c = torch.tensor([0.4, -0.3, 0.2], dtype=torch.float64)
    r = pose_shape.pose_error(hand, q, root + c, q, root)
    t = hand.tensors(dtype=torch.float64)
    wrist = forward_kinematics(quaternion_to_matrix(q), t["bind"], t["parents"], root)[:, 0, :3, :3]
    local = torch.einsum("nji,j->ni", wrist, c)  # c in each frame's wrist frame
    assert r["vertex_mm"] == pytest.approx(float(c.norm()), rel=1e-9)
    assert np.allclose(r["shared_xyz_mm"], local.mean(0).numpy(), atol=1e-9)
    assert r["spread_mm"] == pytest.approx(float((local - local.mean(0)).norm(dim=1).pow(2).mean().sqrt()), abs=1e-9)
    assert r["wrist_deg"] == pytest.approx(0.0, abs=1e-5)


def test_pose_shape_opposite_shifts_share_nothing_and_a_wrist_turn_is_its_angle(toy_hand_folder):
    """Two frames at rest, wrists shifted by +c and -c in the (identity) wrist frame: shared
    0, spread |c|; a third pose turning only the root joint by 7 degrees reads 7."""
    import math

    import torch

    pose_shape = _module("pose_shape")
    hand = _toy_hand(toy_hand_folder)
    J = hand.n_joints
    q = torch.zeros(2, J, 4, dtype=torch.float64)
    q[..., 0] = 1
    root = torch.zeros(2, 3, dtype=torch.float64)
    c = torch.tensor([[0.5, 0.0, -0.5], [-0.5, 0.0, 0.5]], dtype=torch.float64)
    r = pose_shape.pose_error(hand, q, root + c, q, root)
    assert r["shared_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["spread_mm"] == pytest.approx(math.sqrt(0.5), rel=1e-9)
    turned = q[:1].clone()
    half = math.radians(7.0) / 2
    turned[0, 0] = torch.tensor([math.cos(half), 0.0, math.sin(half), 0.0], dtype=torch.float64)
    r = pose_shape.pose_error(hand, turned, root[:1], q[:1], root[:1])
    assert r["wrist_deg"] == pytest.approx(7.0, rel=1e-6)


def test_emit_json_prints_one_line_and_writes_the_same_object(tmp_path, capsys):
    import json

    out = {"cpu": "x", "rows": {"a": {"vertex_mm": 0.25}}, "frames": [1, 2]}
    assert _module("machine").emit_json(out, tmp_path / "o.json") == 0
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 1 and json.loads(printed[0]) == out
    assert json.loads((tmp_path / "o.json").read_text()) == out
