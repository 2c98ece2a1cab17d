"""The camera half of the shift augmentation on hand-made top-down frames."""

from __future__ import annotations

import math

import numpy as np

from anchortools.dataset.frame_shift import EGO_RGB, ego_mask, shift_topdown

PX = 4.0  # px per metre
EGO = (160.0, 240.0)  # (u, v): the ego's centre
GREY = (100, 100, 100)


def _frame(lines_left_m: tuple[float, ...] = (), dots: tuple[tuple[float, float], ...] = ()
           ) -> np.ndarray:
    """A 320 x 320 grey frame, white lane lines at the given left offsets (negative: right),
    white 3x3 dots at (forward, left) points, and the ego's green 5 x 2 m box."""
    img = np.full((320, 320, 3), GREY, np.uint8)
    for left in lines_left_m:
        u = round(EGO[0] - left * PX)
        img[:, u - 1:u + 1] = 255
    for fwd, left in dots:
        u, v = round(EGO[0] - left * PX), round(EGO[1] - fwd * PX)
        img[v - 1:v + 2, u - 1:u + 2] = 255
    img[230:250, 156:164] = EGO_RGB
    return img


def _white_columns(img: np.ndarray, row: int) -> np.ndarray:
    return np.nonzero(img[row, :, 0] > 200)[0]


def test_a_sideways_shift_moves_the_lane_lines_and_keeps_the_ego() -> None:
    img = _frame(lines_left_m=(-3.5, 0.0 + 5.0))
    out = shift_topdown(img, (0.0, 1.0), 0.0, PX, EGO)  # ego moved 1 m to the left
    cols = _white_columns(out, 100)
    # the line 3.5 m to the right is now 4.5 m to the right, the one 5 m left is 4 m left
    right, left = cols[cols > EGO[0]], cols[cols < EGO[0]]
    assert abs(right.mean() + 0.5 - (EGO[0] + 4.5 * PX)) <= 1
    assert abs(left.mean() + 0.5 - (EGO[0] - 4.0 * PX)) <= 1
    # the ego's box is where it was, and only there
    green = ego_mask(out, EGO, 14.0)
    ys, xs = np.nonzero(green)
    assert ys.min() >= 228 and ys.max() <= 251 and xs.min() >= 154 and xs.max() <= 165
    assert ego_mask(out, EGO, 1000.0).sum() == green.sum()


def test_a_turn_moves_a_point_ahead_to_the_right() -> None:
    img = _frame(dots=((40.0, 0.0),))
    psi = math.radians(10.0)
    out = shift_topdown(img, (0.0, 0.0), psi, PX, EGO)
    # x' = R(-psi) x: 40 m ahead becomes (40 cos psi, -40 sin psi)
    fwd, left = 40 * math.cos(psi), -40 * math.sin(psi)
    want = (EGO[0] - left * PX, EGO[1] - fwd * PX)
    vv, uu = np.nonzero(out[..., 0] > 150)
    keep = vv < 200  # the dot, not the ego
    assert keep.any()
    got = (uu[keep].mean() + 0.5, vv[keep].mean() + 0.5)
    assert abs(got[0] - want[0]) < 1.5 and abs(got[1] - want[1]) < 1.5


def test_no_shift_is_the_same_frame_and_unseen_ground_is_grey() -> None:
    img = _frame(lines_left_m=(-3.5,), dots=((30.0, 2.0),))
    same = shift_topdown(img, (0.0, 0.0), 0.0, PX, EGO)
    assert np.abs(same.astype(int) - img.astype(int)).max() <= 1
    out = shift_topdown(img, (0.0, -10.0), 0.0, PX, EGO)  # 10 m to the right
    assert (out[:, :30] == GREY).all()  # the left 40 px were 10 m left of the old frame's edge
