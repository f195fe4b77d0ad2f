import numpy as np
import pytest
import warp as wp
from scipy.spatial import cKDTree

from warpface.nearest import PointIndex, nearest


def _check(q, t, device):
    d, i = nearest(q, t, device=device)
    d2, i2 = cKDTree(t).query(q)
    assert np.allclose(d, d2, atol=1e-5, rtol=1e-5)
    # indices agree wherever the nearest is unambiguous
    second = cKDTree(t).query(q, k=2)[0][:, 1]
    clear = (second - d2) > 1e-4
    assert (i[clear] == i2[clear]).all()


def test_random_points(device):
    rng = np.random.default_rng(0)
    _check(rng.random((3000, 3)).astype(np.float32), rng.random((5000, 3)).astype(np.float32), device)


def test_scan_like_with_far_points(device):
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, (20000, 2))
    surf = np.c_[8 * u[:, 0], 10 * u[:, 1], 3 * np.cos(u[:, 0]) + np.sin(2 * u[:, 1])].astype(np.float32)
    q = surf[:4000] + rng.normal(scale=0.2, size=(4000, 3)).astype(np.float32)
    q[:10] += np.float32(80.0)         # far outside the first search radius: must still be exact
    _check(q, surf[4000:], device)


def test_grouped_frames_only_see_their_own_points(device):
    rng = np.random.default_rng(2)
    frames = [rng.random((n, 3)).astype(np.float32) + 5 * f for f, n in enumerate((500, 800, 300))]
    idx = PointIndex(frames, device=device)
    q = rng.random((200, 3)).astype(np.float32) + 5.0          # near frame 1
    g = np.full(200, 2, np.int32)                              # ...but asked against frame 2
    d, i = idx.nearest(q, g)
    d2, i2 = cKDTree(frames[2]).query(q)
    assert np.allclose(d.numpy(), d2, atol=1e-5)
    assert (i.numpy() - idx.offsets[2] == i2).all()
    # the same frames handed over already concatenated, with their offsets
    joined = PointIndex(np.concatenate(frames), device=device, group_offsets=idx.offsets)
    dj, ij = joined.nearest(q, g)
    assert np.array_equal(ij.numpy(), i.numpy()) and np.array_equal(dj.numpy(), d.numpy())
    with pytest.raises(ValueError, match="offsets end at"):
        PointIndex(np.concatenate(frames), device=device, group_offsets=[0, 500, 1000])
    # each frame searched in its own grid: an empty frame among them finds nothing, the others stay exact, and
    # queries without groups still search every frame
    frames.insert(1, np.zeros((0, 3), np.float32))
    idx = PointIndex(frames, device=device)
    q = rng.random((300, 3)).astype(np.float32) * 12.0
    g = np.arange(300, dtype=np.int32) % 4
    d, i = idx.nearest(q, g)
    d, i = d.numpy(), i.numpy()
    assert (i[g == 1] == -1).all()
    for f in (0, 2, 3):
        d2, i2 = cKDTree(frames[f]).query(q[g == f])
        assert np.allclose(d[g == f], d2, atol=1e-5) and (i[g == f] - idx.offsets[f] == i2).all()
    da, ia = idx.nearest(q)
    d2, i2 = cKDTree(np.concatenate(frames)).query(q)
    assert np.allclose(da.numpy(), d2, atol=1e-5) and (ia.numpy() == i2).all()


def test_point_to_plane_on_a_plane(device):
    rng = np.random.default_rng(3)
    plane = np.c_[rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)].astype(np.float32)
    idx = PointIndex(plane, device=device)
    q = np.c_[rng.uniform(-0.5, 0.5, (100, 2)), np.full(100, 0.05)].astype(np.float32)
    _, i = idx.nearest(q)
    e = idx.point_to_plane(q, i, idx.normals()).numpy()
    assert np.allclose(e, 0.05, atol=1e-3)


def test_facing_nearest_skips_the_facing_sheet(device):
    # two parallel sheets 1 mm apart that face each other, like the lips at rest: a query just under the upper
    # sheet with the upper sheet's normal must get the upper sheet even where the lower one is nearer
    rng = np.random.default_rng(4)
    xy = rng.uniform(-1, 1, (3000, 2))
    upper = np.c_[xy, np.full(3000, 0.05)]
    lower = np.c_[xy[:, ::-1], np.full(3000, -0.05)]
    pts = np.concatenate([upper, lower]).astype(np.float32)
    nrm = np.concatenate([np.tile([0, 0, -1.0], (3000, 1)), np.tile([0, 0, 1.0], (3000, 1))]).astype(np.float32)
    idx = PointIndex(pts, device=device)
    q = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.full(200, -0.03)].astype(np.float32)
    qn = np.tile([0, 0, -1.0], (200, 1))
    plain = idx.nearest(q)[1].numpy()
    assert (plain >= 3000).all()                               # without normals: the lower sheet, 2 mm nearer
    d, i = idx.nearest(q, facing=(qn, nrm, 0.5))
    i = i.numpy()
    assert (i < 3000).all()
    ref = np.linalg.norm(upper[None, :, :] - q[:, None, :], axis=2)
    assert (i == ref.argmin(1)).all()                          # and the exact nearest of the upper sheet
    assert np.allclose(d.numpy(), ref.min(1), atol=1e-5)
    _, none = idx.nearest(q, facing=(np.tile([1.0, 0, 0], (200, 1)), nrm, 0.5))
    assert (none.numpy() == -1).all()                          # nothing faces +x anywhere


def test_oriented_normals_keep_one_side_over_a_dimple(device):
    """A sheet with a deep dimple (as nostrils or a mouth corner are): the rule 'away from the centre' flips the
    dimple's floor, the orientation spread over the surface keeps one side out everywhere.
    """
    rng = np.random.default_rng(2)
    n = 20000
    xy = rng.uniform(-5.0, 5.0, (n, 2))
    c = np.array([3.0, 3.0])
    r = np.linalg.norm(xy - c, axis=1)
    inside = r < 1.0
    z = np.where(inside, -np.sqrt(np.maximum(1.0 - r * r, 0.0)), 0.0)     # a half-sphere hole of radius 1
    P = np.c_[xy, z]
    N = np.where(inside[:, None], np.c_[c - xy, -z] , [0.0, 0.0, 1.0])    # towards the hole's centre, and up
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    idx = PointIndex(P.astype(np.float32), device=device)
    got = idx.oriented_normals(P - P.mean(0))
    agree = (got * N).sum(1) > 0
    assert agree.mean() > 0.98 or agree.mean() < 0.02, agree.mean()
    plain = idx.normals().numpy()
    plain = plain * np.where(((P - P.mean(0)) * plain).sum(1) < 0, -1.0, 1.0)[:, None]
    naive = ((plain * N).sum(1) > 0)[inside]
    assert naive.mean() < 0.5                                      # the centre rule alone flips the dimple


def test_far_queries_climb_the_grids_and_stay_exact(device):
    # a scan-like sheet and queries from on it to 40 spacings off it: every round's grid is searched exactly
    rng = np.random.default_rng(3)
    t = np.c_[rng.uniform(-5, 5, (20000, 2)), 0.05 * rng.normal(size=20000)].astype(np.float32)
    q = np.c_[rng.uniform(-6, 6, (3000, 2)), rng.choice([0.0, 0.1, 0.5, 1.0, 3.0], 3000)].astype(np.float32)
    _check(q, t, device)


def test_query_order_changes_nothing_but_speed(device):
    from warpface.nearest import spatial_order
    rng = np.random.default_rng(4)
    t = rng.random((8000, 3)).astype(np.float32)
    q = rng.random((4000, 3)).astype(np.float32)
    order = spatial_order(q, 0.05)
    assert np.array_equal(np.sort(order), np.arange(len(q)))
    idx = PointIndex(t, device=device)
    d0, i0 = idx.nearest(q)
    d1, i1 = idx.nearest(q, order=order)
    assert np.array_equal(d0.numpy(), d1.numpy()) and np.array_equal(i0.numpy(), i1.numpy())


def test_unordered_queries_are_taken_by_frame_and_cell_with_the_same_answers(device):
    from warpface.nearest import NEAREST_ORDER_MIN
    rng = np.random.default_rng(14)
    frames = [rng.random((3000, 3)).astype(np.float32) for _ in range(3)]
    idx = PointIndex(frames, device=device)
    n = NEAREST_ORDER_MIN + 500
    q = rng.random((n, 3)).astype(np.float32) * 1.2 - 0.1
    q[7] = np.nan
    q[11] += 40.0
    g = rng.integers(0, 3, n).astype(np.int32)
    qa, ga = wp.array(q, dtype=wp.vec3, device=device), wp.array(g, dtype=wp.int32, device=device)
    order = idx.query_order(qa, ga).numpy()
    assert np.array_equal(np.sort(order), np.arange(n))
    # frame by frame, and inside a frame by plane, row and column of the base cell (clamped to the targets' box)
    cells = int(np.floor((idx.hi - idx.lo).max() / idx.cell) + 1)
    c = np.clip(np.floor((q - idx.lo) * np.float32(1.0 / idx.cell)), 0, cells - 1)
    key = np.lexsort((c[:, 0], c[:, 1], c[:, 2], g))
    finite = np.isfinite(q).all(1)
    assert np.array_equal(g[order], np.sort(g))
    ok = finite[order]
    assert np.array_equal(order[ok], key[np.isin(key, np.flatnonzero(finite))])
    d0, i0 = idx.nearest(q, g)                                    # sorted on the device
    d1, i1 = idx.nearest(q, g, order=np.arange(n, dtype=np.int32))  # as given
    assert np.array_equal(d0.numpy(), d1.numpy(), equal_nan=True) and np.array_equal(i0.numpy(), i1.numpy())
    assert i0.numpy()[7] == -1 and np.isfinite(d0.numpy()[11])


def test_a_query_that_is_not_finite_finds_nothing_and_stops_nothing(device):
    rng = np.random.default_rng(5)
    t = rng.random((1000, 3)).astype(np.float32)
    q = np.array([[0.5, 0.5, 0.5], [np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0], [30.0, 30.0, 30.0]], np.float32)
    d, i = nearest(q, t, device=device)
    assert i[1] == -1 and i[2] == -1
    ok = [0, 3]
    d2, i2 = cKDTree(t).query(q[ok])
    assert np.allclose(d[ok], d2, rtol=1e-5) and (i[ok] == i2).all()


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def test_oriented_normals_part_touching_sheets_by_their_motion(device):
    """Two spheres 0.4 point spacings apart (as closed lips are): in one frame nothing tells their sheets apart, and
    the side carried across the contact turns one of them inside out. Given frames in which the second moves away
    and swells by 20 % (skin strain), every normal faces out.
    """
    n = 4000
    u = _fibonacci_sphere(n)
    gap = 0.4 * np.sqrt(4.0 * np.pi / n)
    P = np.r_[u, u + [2.0 + gap, 0.0, 0.0]]
    motion = np.stack([np.r_[u, s * u + [2.0 + gap + d, 0.0, 0.0]] for s, d in ((1.0, 0.0), (1.1, 0.2), (1.2, 0.5))])
    idx = PointIndex(P.astype(np.float32), device=device)
    still = idx.oriented_normals(P - P.mean(0))
    moving = idx.oriented_normals(P - P.mean(0), motion=motion)
    out = np.r_[u, u]
    assert ((moving * out).sum(1) > 0).all()
    assert ((still * out).sum(1) > 0).mean() < 0.9                # the contact misleads a single frame
    with pytest.raises(ValueError, match="motion"):
        idx.oriented_normals(P - P.mean(0), motion=motion[:, :10])


def test_the_exhaustive_tail_gives_the_grid_search_answers(device):
    # a GPU answers the queries still open at sqrt(n / NEAREST_EXHAUSTIVE_WORK) spacings by comparing every target of their frame;
    # forced on here (any device), it must give the grid search's answers bit for bit: far queries, a frame with no
    # points, a query that is not finite, and the facing test; split over any number of lanes a query
    rng = np.random.default_rng(6)
    frames = [rng.random((n, 3)).astype(np.float32) + 3 * f for f, n in enumerate((2000, 0, 1500))]
    q = np.concatenate([rng.random((600, 3)), 20 * rng.random((60, 3))]).astype(np.float32)
    q[5] = np.nan
    g = rng.choice([0, 1, 2], len(q)).astype(np.int32)
    frames[0][[3, 1500]] = -5.0                # a tie, far away: the lower index wins in every lane split
    q[7], g[7] = -9.0, 0
    answers = []
    for spacings, lanes in ((None, 1), (0.5, 1), (0.5, 7), (4.0, 64)):
        idx = PointIndex(frames, device=device)
        idx.exhaustive_spacings, idx.exhaustive_lanes = spacings, lanes
        d, i = idx.nearest(q, g)
        answers.append((d.numpy(), i.numpy()))
    for d, i in answers[1:]:
        assert np.array_equal(i, answers[0][1]) and np.array_equal(d[i >= 0], answers[0][0][i >= 0])
    i = answers[0][1]
    assert i[7] == 3
    assert (i[g == 1] == -1).all() and i[5] == -1 and (i[(g != 1) & (np.arange(len(q)) != 5)] >= 0).all()

    sheet = np.c_[rng.uniform(-1, 1, (3000, 2)), np.zeros(3000)].astype(np.float32)
    nrm = np.tile(np.float32([0, 0, 1]), (3000, 1))
    nrm[::2] *= -1
    qs = np.c_[rng.uniform(-3, 3, (300, 2)), rng.uniform(-1, 1, 300)].astype(np.float32)
    qn = np.tile([0, 0, 1.0], (300, 1))
    facing = []
    for spacings, lanes in ((None, 1), (0.5, 5)):
        idx = PointIndex(sheet, device=device)
        idx.exhaustive_spacings, idx.exhaustive_lanes = spacings, lanes
        d, i = idx.nearest(qs, facing=(qn, nrm, 0.5))
        facing.append((d.numpy(), i.numpy()))
    assert np.array_equal(facing[0][1], facing[1][1]) and np.array_equal(facing[0][0], facing[1][0])
    assert (facing[0][1] % 2 == 1).all()                       # only the targets that face +z


def test_an_index_measures_its_frames_as_numpy_does(device):
    from warpface.geometry import bounds, surface_spacing
    rng = np.random.default_rng(12)
    frames = [(rng.normal(size=(n, 3)) * [4, 3, 1] + f).astype(np.float32) for f, n in enumerate((3000, 0, 1, 2500))]
    idx = PointIndex(frames, device=device)
    every = np.concatenate(frames)
    assert idx.cell == 3.0 * float(np.median([surface_spacing(f) for f in frames if len(f)]))
    lo, hi = bounds(every)
    assert idx.diagonal == float(np.linalg.norm(hi - lo))
    np.testing.assert_allclose(idx.centre, every.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(idx._groups.numpy(), np.repeat([0, 1, 2, 3], [3000, 0, 1, 2500]))
    one = PointIndex(frames[0], device=device)
    assert one.cell == 3.0 * surface_spacing(frames[0]) and one._groups is None


def test_plane_offsets_find_each_points_noise_along_its_normal(device):
    # a sheet z = 0 scanned with 0.1-unit noise along z: the plane fitted to each point's neighbours lies near
    # z = 0, so the point moved back by its offset along its normal is several times closer to the sheet
    rng = np.random.default_rng(21)
    noise = 0.1 * rng.normal(size=20000)
    t = np.c_[rng.uniform(-20, 20, (20000, 2)), noise].astype(np.float32)
    idx = PointIndex(t, device=device)
    normals = idx.normals()
    off = idx.plane_offsets(normals).numpy()
    n = normals.numpy()
    inner = (np.abs(t[:, :2]) < 18).all(1)
    fitted = t[:, 2] + off * n[:, 2]
    assert np.abs(fitted[inner]).mean() < 0.3 * np.abs(noise[inner]).mean()
    # the offset is along the point's own normal, whichever way that points
    flipped = wp.array(-n, dtype=wp.vec3, device=device)
    assert np.allclose(idx.plane_offsets(flipped).numpy(), -off, atol=1e-6)
    # filled in the normals' own pass, they are the same plane (to rounding: CUDA may fuse the sums differently)
    fused = wp.empty(len(t), dtype=float, device=device)
    again = idx.normals(offsets=fused)
    np.testing.assert_array_equal(again.numpy(), n)
    np.testing.assert_allclose(fused.numpy(), off, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="one entry per point"):
        idx.normals(offsets=wp.empty(3, dtype=float, device=device))


def test_wrapping_grids_and_targets_that_are_not_finite(device):
    # grids of 4 cells a side over a cloud 30 cells wide: every cell holds points from many places (its hash) and a
    # wide search box wraps round the grid; the answers stay exact, and a NaN target is never one
    rng = np.random.default_rng(12)
    t = (rng.random((6000, 3)) * 10).astype(np.float32)
    t[::97] = np.nan
    q = (rng.random((2000, 3)) * 12 - 1).astype(np.float32)
    q[:5] += np.float32(40.0)
    finite = np.isfinite(t).all(1)
    d, i = PointIndex(t, device=device, dims=4).nearest(q)
    d, i = d.numpy(), i.numpy()
    tree = cKDTree(t[finite])
    d2, i2 = tree.query(q)
    assert np.allclose(d, d2, atol=1e-5, rtol=1e-5)
    assert finite[i].all()
    clear = (tree.query(q, k=2)[0][:, 1] - d2) > 1e-4
    assert (i[clear] == np.flatnonzero(finite)[i2[clear]]).all()
