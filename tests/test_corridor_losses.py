"""The corridor losses against plain numpy loops, gradcheck, and hand-made penetration cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cordriver.corridor.losses import (
    CorridorLossConfig,
    agent_safety_loss,
    area_loss,
    corridor_l1_loss,
    corridor_losses,
    corridor_to_params,
    map_safety_loss,
    max_penetration,
    params_to_corridor,
    select_command,
    weighted_total,
)
from cordriver.errors import InputError

# --------------------------------------------------------------------------------------------
# Plain numpy references: loops over samples, steps and points, nothing vectorised
# --------------------------------------------------------------------------------------------


def np_depth(px: float, py: float, rect6: np.ndarray) -> float:
    cx, cy, c, s, length, width = rect6
    yaw = math.atan2(s, c)
    dx, dy = px - cx, py - cy
    x = math.cos(yaw) * dx + math.sin(yaw) * dy
    y = -math.sin(yaw) * dx + math.cos(yaw) * dy
    if abs(x) < length / 2 and abs(y) < width / 2:
        return min(length / 2 - abs(x), width / 2 - abs(y))
    return 0.0


def np_reduce(per_step: np.ndarray, valid: np.ndarray, reduction: str) -> float:
    b, n = per_step.shape
    total = sum(per_step[i, t] for i in range(b) for t in range(n) if valid[i, t])
    if reduction == "sum":
        return total / b
    count = sum(1 for i in range(b) for t in range(n) if valid[i, t])
    return total / max(count, 1)


def np_corners(box: np.ndarray) -> list[tuple[float, float]]:
    x, y, yaw, length, width = box
    out = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lx, ly = sx * length / 2, sy * width / 2
        out.append((x + math.cos(yaw) * lx - math.sin(yaw) * ly, y + math.sin(yaw) * lx + math.cos(yaw) * ly))
    return out


def np_map_loss(pred, curbs, curb_valid, step_valid, reduction):
    b, n, _ = pred.shape
    per = np.zeros((b, n))
    for i in range(b):
        for t in range(n):
            depths = [np_depth(*curbs[i, p], pred[i, t]) for p in range(curbs.shape[1]) if curb_valid[i, p]]
            per[i, t] = max(depths, default=0.0)
    return np_reduce(per, step_valid, reduction)


def np_agent_loss(pred, boxes, box_valid, step_valid, reduction):
    b, n, _ = pred.shape
    per = np.zeros((b, n))
    for i in range(b):
        for t in range(n):
            depths = [
                np_depth(px, py, pred[i, t])
                for a in range(boxes.shape[1])
                if box_valid[i, a, t]
                for px, py in np_corners(boxes[i, a, t])
            ]
            per[i, t] = max(depths, default=0.0)
    return np_reduce(per, step_valid, reduction)


def np_cor_loss(pred, target, valid, command, reduction):
    b, c, n, k = pred.shape
    total, count = 0.0, 0
    for i in range(b):
        for t in range(n):
            if not valid[i, t]:
                continue
            cx, cy, yaw, length, width = target[i, t]
            goal = [cx, cy, math.cos(yaw), math.sin(yaw), length, width]
            for j in range(k):
                total += abs(pred[i, command[i], t, j] - goal[j])
                count += 1
    return total / (b * c * n * k) if reduction == "all" else total / max(count, 1)


def np_area_loss(pred, step_valid, alpha, reduction):
    b, n, _ = pred.shape
    per = np.array([[math.exp(-alpha * pred[i, t, 4] * pred[i, t, 5]) for t in range(n)] for i in range(b)])
    return np_reduce(per, step_valid, reduction)


def random_case(rng: np.random.Generator, b=3, n=6, p=20, a=4):
    yaw = rng.uniform(-math.pi, math.pi, (b, n))
    pred = np.stack(
        [
            rng.uniform(-5, 15, (b, n)),
            rng.uniform(-3, 3, (b, n)),
            np.cos(yaw) * rng.uniform(0.5, 1.5, (b, n)),  # unnormalised, as a head outputs
            np.sin(yaw) * rng.uniform(0.5, 1.5, (b, n)),
            rng.uniform(2, 25, (b, n)),
            rng.uniform(1, 10, (b, n)),
        ],
        -1,
    )
    curbs = np.stack([rng.uniform(-10, 25, (b, p)), rng.uniform(-8, 8, (b, p))], -1)
    boxes = np.stack(
        [
            rng.uniform(-10, 25, (b, a, n)),
            rng.uniform(-8, 8, (b, a, n)),
            rng.uniform(-math.pi, math.pi, (b, a, n)),
            rng.uniform(1, 5, (b, a, n)),
            rng.uniform(0.5, 2.5, (b, a, n)),
        ],
        -1,
    )
    target = np.stack(
        [
            rng.uniform(-5, 15, (b, n)),
            rng.uniform(-3, 3, (b, n)),
            rng.uniform(-math.pi, math.pi, (b, n)),
            rng.uniform(2, 25, (b, n)),
            rng.uniform(1, 10, (b, n)),
        ],
        -1,
    )
    return {
        "pred": pred,
        "per_command": rng.normal(0, 3, (b, 3, n, 6)),
        "command": rng.integers(0, 3, b),
        "target": target,
        "target_valid": rng.random((b, n)) < 0.8,
        "curbs": curbs,
        "curb_valid": rng.random((b, p)) < 0.8,
        "boxes": boxes,
        "box_valid": rng.random((b, a, n)) < 0.8,
        "step_valid": rng.random((b, n)) < 0.8,
    }


T = torch.as_tensor


@pytest.mark.parametrize("reduction", ["sum", "mean"])
@pytest.mark.parametrize("seed", range(4))
def test_safety_and_area_losses_match_numpy(seed, reduction):
    c = random_case(np.random.default_rng(seed))
    got = map_safety_loss(T(c["pred"]), T(c["curbs"]), T(c["curb_valid"]), T(c["step_valid"]), reduction)
    want = np_map_loss(c["pred"], c["curbs"], c["curb_valid"], c["step_valid"], reduction)
    assert float(got) == pytest.approx(want, abs=1e-12)
    got = agent_safety_loss(T(c["pred"]), T(c["boxes"]), T(c["box_valid"]), T(c["step_valid"]), reduction)
    want = np_agent_loss(c["pred"], c["boxes"], c["box_valid"], c["step_valid"], reduction)
    assert float(got) == pytest.approx(want, abs=1e-12)
    got = area_loss(T(c["pred"]), T(c["step_valid"]), 0.01, reduction)
    assert float(got) == pytest.approx(np_area_loss(c["pred"], c["step_valid"], 0.01, reduction), abs=1e-12)


@pytest.mark.parametrize("reduction", ["all", "supervised"])
@pytest.mark.parametrize("seed", range(4))
def test_corridor_l1_matches_numpy(seed, reduction):
    c = random_case(np.random.default_rng(seed))
    got = corridor_l1_loss(
        T(c["per_command"]), T(c["target"]), T(c["target_valid"]), T(c["command"]), reduction
    )
    want = np_cor_loss(c["per_command"], c["target"], c["target_valid"], c["command"], reduction)
    assert float(got) == pytest.approx(want, abs=1e-12)


def test_only_the_logged_command_is_supervised():
    c = random_case(np.random.default_rng(7))
    pred = T(c["per_command"]).requires_grad_()
    corridor_l1_loss(pred, T(c["target"]), T(c["target_valid"]), T(c["command"])).backward()
    grad = pred.grad.abs().sum((2, 3))  # (B, C)
    for i, cmd in enumerate(c["command"]):
        others = [k for k in range(3) if k != cmd]
        assert float(grad[i, others].sum()) == 0.0
        assert float(grad[i, cmd]) > 0.0 or not c["target_valid"][i].any()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), b=st.integers(1, 3), n=st.integers(1, 6), p=st.integers(0, 12))
def test_map_loss_property_against_numpy(seed, b, n, p):
    c = random_case(np.random.default_rng(seed), b=b, n=n, p=p, a=2)
    for reduction in ("sum", "mean"):
        got = map_safety_loss(T(c["pred"]), T(c["curbs"]), T(c["curb_valid"]), T(c["step_valid"]), reduction)
        want = np_map_loss(c["pred"], c["curbs"], c["curb_valid"], c["step_valid"], reduction)
        assert float(got) == pytest.approx(want, abs=1e-12)


# --------------------------------------------------------------------------------------------
# Gradients
# --------------------------------------------------------------------------------------------


def test_gradcheck_all_losses():
    c = random_case(np.random.default_rng(11), b=2, n=3, p=30, a=3)
    # make sure several points sit inside the rectangles so the safety terms are active
    pred = c["pred"].copy()
    pred[..., 0], pred[..., 1], pred[..., 4], pred[..., 5] = 5.0, 0.0, 30.0, 12.0
    pred += np.random.default_rng(1).normal(0, 0.3, pred.shape)
    curbs, boxes = T(c["curbs"]), T(c["boxes"])
    assert float(max_penetration(T(pred), curbs).min()) > 0
    x = T(pred).clone().requires_grad_()
    per_command = T(c["per_command"]).clone().requires_grad_()
    sv = T(c["step_valid"])
    for fn in (
        lambda r: map_safety_loss(r, curbs, T(c["curb_valid"]), sv),
        lambda r: agent_safety_loss(r, boxes, T(c["box_valid"]), sv, "mean"),
        lambda r: area_loss(r, sv, 0.01),
    ):
        assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(
        lambda q: corridor_l1_loss(q, T(c["target"]), T(c["target_valid"]), T(c["command"])),
        (per_command,),
        eps=1e-6,
        atol=1e-7,
    )


def test_obstacles_are_detached():
    pred = torch.tensor([[[5.0, 0.0, 1.0, 0.0, 20.0, 6.0]]], dtype=torch.float64, requires_grad=True)
    curbs = torch.tensor([[[5.0, 2.5]]], dtype=torch.float64, requires_grad=True)
    boxes = torch.tensor([[[[5.0, 0.0, 0.0, 2.0, 1.0]]]], dtype=torch.float64, requires_grad=True)
    (map_safety_loss(pred, curbs) + agent_safety_loss(pred, boxes)).backward()
    assert curbs.grad is None and boxes.grad is None
    assert pred.grad.abs().sum() > 0


# --------------------------------------------------------------------------------------------
# Hand-made penetration cases: a 10 m x 4 m rectangle at (2, 1), yaw 90 deg (length along +y)
# --------------------------------------------------------------------------------------------

RECT = torch.tensor([[[2.0, 1.0, 0.0, 1.0, 10.0, 4.0]]], dtype=torch.float64)  # cos 0, sin 1


@pytest.mark.parametrize(
    ("testcase_name", "point", "depth"),
    [
        ("centre", (2.0, 1.0), 2.0),  # min(5, 2)
        ("just_inside_long_side", (3.99, 1.0), 0.01),  # 1.99 m right of centre, width half 2
        ("just_inside_short_side", (2.0, 5.99), 0.01),  # 4.99 m along the length, half 5
        ("near_corner", (3.9, 5.8), 0.1),  # min(5 - 4.8, 2 - 1.9) = min(0.2, 0.1)
        ("on_the_edge", (4.0, 1.0), 0.0),
        ("just_outside", (4.01, 1.0), 0.0),
        ("outside_corner", (4.5, 6.5), 0.0),
        ("far_away", (-30.0, 40.0), 0.0),
    ],
)
def test_hand_made_penetration(testcase_name, point, depth):
    pts = torch.tensor([[point]], dtype=torch.float64)  # (B=1, P=1, 2)
    assert float(max_penetration(RECT, pts)[0, 0]) == pytest.approx(depth, abs=1e-12), testcase_name


def test_max_over_points_and_masks():
    pts = torch.tensor([[(3.9, 5.8), (2.0, 1.0), (2.5, 1.0)]], dtype=torch.float64)
    assert float(max_penetration(RECT, pts)[0, 0]) == pytest.approx(2.0)
    mask = torch.tensor([[True, False, True]])
    assert float(max_penetration(RECT, pts, mask)[0, 0]) == pytest.approx(1.5)
    assert float(max_penetration(RECT, pts, torch.zeros(1, 3, dtype=torch.bool))[0, 0]) == 0.0
    assert float(max_penetration(RECT, pts[:, :0])[0, 0]) == 0.0


def test_paper_sum_and_official_mean_reductions():
    pred = RECT.expand(2, 6, 6).clone()
    curbs = torch.tensor([[(2.0, 1.0)], [(100.0, 0.0)]], dtype=torch.float64)
    step_valid = torch.ones(2, 6, dtype=torch.bool)
    step_valid[0, 3:] = False
    # sample 0: 3 valid steps at depth 2; sample 1: nothing inside
    assert float(map_safety_loss(pred, curbs, step_valid=step_valid, reduction="sum")) == pytest.approx(3.0)
    assert float(map_safety_loss(pred, curbs, step_valid=step_valid, reduction="mean")) == pytest.approx(
        6 / 9
    )


# --------------------------------------------------------------------------------------------
# Plumbing
# --------------------------------------------------------------------------------------------


def test_params_round_trip_and_select_command():
    rng = np.random.default_rng(3)
    corridor = T(
        np.stack(
            [
                rng.normal(size=8),
                rng.normal(size=8),
                rng.uniform(-3, 3, 8),
                rng.uniform(1, 9, 8),
                rng.uniform(1, 9, 8),
            ],
            -1,
        )
    )
    back = params_to_corridor(corridor_to_params(corridor))
    assert torch.allclose(back, corridor)
    x = torch.arange(2 * 3 * 4).view(2, 3, 4)
    assert select_command(x, torch.tensor([2, 0])).tolist() == [x[0, 2].tolist(), x[1, 0].tolist()]
    with pytest.raises(InputError, match="command ids"):
        select_command(x, torch.tensor([3, 0]))


def test_corridor_losses_front_end_and_config():
    c = random_case(np.random.default_rng(5))
    out = corridor_losses(
        T(c["per_command"]),
        command=T(c["command"]),
        target=T(c["target"]),
        target_valid=T(c["target_valid"]),
        curb_points=T(c["curbs"]),
        agent_boxes=T(c["boxes"]),
        agent_valid=T(c["box_valid"]),
    )
    assert set(out) == {"cor", "map", "agent", "area"}
    chosen = select_command(T(c["per_command"]), T(c["command"]))
    assert float(out["map"]) == pytest.approx(
        float(map_safety_loss(chosen, T(c["curbs"]), step_valid=T(c["target_valid"])))
    )
    cfg = CorridorLossConfig(map_weight=2.0, area_weight=0.0)
    total = weighted_total(out, cfg)
    assert float(total) == pytest.approx(float(out["cor"] + 2 * out["map"] + out["agent"]))
    with pytest.raises(ValueError, match="step_reduction"):
        CorridorLossConfig(step_reduction="max")
    with pytest.raises(InputError, match="needs command"):
        corridor_losses(T(c["per_command"]))
    with pytest.raises(InputError, match="pred must be"):
        corridor_l1_loss(torch.zeros(2, 6, 5), T(c["target"])[:2], T(c["target_valid"])[:2])


def test_max_penetration_agrees_with_the_numpy_twin():
    from cordriver.geometry import rect_penetration_depth

    c = random_case(np.random.default_rng(9), b=2, n=6, p=40)
    got = max_penetration(T(c["pred"]), T(c["curbs"])).numpy()
    rects = params_to_corridor(T(c["pred"])).numpy()  # (B, N, 5)
    want = rect_penetration_depth(np.broadcast_to(c["curbs"][:, None], (2, 6, 40, 2)), rects).max(-1)
    assert np.allclose(got, want, atol=1e-12)
