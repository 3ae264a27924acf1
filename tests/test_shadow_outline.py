"""The outline geometry of `mitk_ops.shadow.outline`: joining lines and keeping each line on
its rendered corners (the whole-outline fit's derivatives are taken along the lines, the
matte is rendered from the corners)."""

from __future__ import annotations

import numpy as np
import pytest

from mitk_ops.shadow.outline import Line, lines_through_corners, merge_adjacent_lines, render_matte


def line(p0, p1, outward):
    """The line from `p0` to `p1`, its normal on the side of `outward` (the light)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    direction = (p1 - p0) / np.hypot(*(p1 - p0))
    normal = np.array([-direction[1], direction[0]])
    normal *= np.sign(normal @ np.asarray(outward, float))
    return Line(0.5 * (p0 + p1), direction, normal, "fitted")


def rectangle_with_split_top():
    """A 400 x 200 px rectangle whose top edge is two collinear lines of 200 px each."""
    corners = [(100, 100), (300, 100), (500, 100), (500, 300), (100, 300)]
    outward = [(0, -1), (0, -1), (1, 0), (0, 1), (-1, 0)]
    lines = [line(corners[i], corners[(i + 1) % 5], outward[i]) for i in range(5)]
    return np.array(corners, float), lines


def test_joining_two_long_collinear_lines_keeps_the_far_corner():
    """The joined line ends where the second one ended, even when that corner is farther
    from the second line's middle than a corner may move in one step (26 px here)."""
    vertices, lines = rectangle_with_split_top()
    joined_vertices, joined_lines, shorter = merge_adjacent_lines(
        vertices, lines, 0, max_move_px=26.0
    )
    assert len(joined_lines) == 4
    assert shorter == pytest.approx(200.0)
    np.testing.assert_allclose(joined_vertices,
                               [(100, 100), (500, 100), (500, 300), (100, 300)], atol=1e-9)
    np.testing.assert_allclose(joined_lines[0].normal, (0, -1), atol=1e-12)


def test_joining_across_the_polygons_first_vertex():
    """Joining the last line with the first (the pair that wraps around) gives the same
    rectangle."""
    vertices, lines = rectangle_with_split_top()
    # start the polygon at the split point: the two top pieces are now lines 4 and 0
    vertices, lines = np.roll(vertices, -1, axis=0), lines[1:] + lines[:1]
    joined_vertices, joined_lines, _ = merge_adjacent_lines(vertices, lines, 4, max_move_px=26.0)
    assert len(joined_lines) == 4
    got = {tuple(np.round(v, 6)) for v in joined_vertices}
    assert got == {(100.0, 100.0), (500.0, 100.0), (500.0, 300.0), (100.0, 300.0)}


def test_a_line_off_its_corners_becomes_their_chord():
    """A line 1.5 px away from the corners it is rendered between is replaced by the
    chord (same side towards the light); lines through their corners are left alone."""
    vertices, lines = rectangle_with_split_top()
    off = lines[2]
    lines[2] = Line(off.point + 1.5 * off.normal, off.direction, off.normal, off.kind)
    fixed = lines_through_corners(vertices, lines)
    assert fixed[2] is not lines[2]
    for corner in (vertices[2], vertices[3]):
        assert abs((corner - fixed[2].point) @ fixed[2].normal) < 1e-9
    assert fixed[2].normal @ lines[2].normal > 0.99
    assert all(fixed[i] is lines[i] for i in (0, 1, 3, 4))


def test_a_chord_renders_the_same_matte():
    """The chord changes the line, not the outline: the matte is rendered from the corners."""
    vertices, lines = rectangle_with_split_top()
    off = lines[2]
    lines[2] = Line(off.point + 1.5 * off.normal, off.direction, off.normal, off.kind)
    before = render_matte([(vertices, lines, 1.0, False, 8e4)], (400, 600), 3.0)
    fixed = lines_through_corners(vertices, lines)
    after = render_matte([(vertices, fixed, 1.0, False, 8e4)], (400, 600), 3.0)
    assert np.abs(after - before).max() < 1e-6
    assert before[200, 300] > 0.99 and before[50, 300] < 0.01
