"""DS histograms, JS-D, Algorithm 1, labelling, S~ and the k-NN window labeller on tiny inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from annotator.method import ds, labelling
from annotator.method.ds import ProfilingError, ds_histograms
from annotator.method.labelling import (
    anchor_window_frames,
    build_profiles,
    category_similarity_matrix,
    choose_typical_frame,
    js_divergence,
    js_divergence_matrix,
    knn_window_labels,
    label_frames,
    scene_category_profile,
)

BACKENDS = ["torch"] + (["numba"] if ds.numba_available() else [])


def unit_rows(n: int, d: int, seed: int) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def vectors_with_similarity(sims: list[float]) -> np.ndarray:
    """2-D unit-ish vectors p with (1, 0) . p == s exactly in float32 (p = (s, sqrt(1 - s^2)))."""
    s = np.asarray(sims, dtype=np.float32)
    return np.stack([s, np.sqrt(np.clip(1 - s.astype(np.float64) ** 2, 0, 1)).astype(np.float32)], axis=1)


# ------------------------------------------------------------------------------------- DS


@pytest.mark.parametrize("backend", BACKENDS)
def test_ds_equals_np_histogram_off_edges(backend: str) -> None:
    q, t = unit_rows(30, 16, 37), unit_rows(200, 16, 38)
    sims = q.astype(np.float64) @ t.T.astype(np.float64)
    edges = np.linspace(-1, 1, 51)
    # precondition (holds for these seeds): no similarity within 5e-6 of an edge, where the
    # float32 matmul's rounding (~1e-7) or np.histogram's edge rounding could decide the bin
    assert np.abs(sims[..., None] - edges).min() > 5e-6
    expected = np.stack([np.histogram(r, bins=edges)[0] for r in sims]) / 200
    got = ds_histograms(q, t, bins=50, backend=backend)
    assert got.dtype == np.float32 and got.shape == (30, 50)
    np.testing.assert_array_equal(got, expected.astype(np.float32))


@pytest.mark.parametrize("backend", BACKENDS)
def test_ds_edge_convention(backend: str) -> None:
    # bins=4: edges -1, -0.5, 0, 0.5, 1 are exact in float32. An inner edge goes right,
    # 1.0 and a hair above into the last bin, -1.0 and below into the first.
    train = vectors_with_similarity([-1.0, -0.5, 0.0, 0.5, 1.0, 0.25])
    train = np.vstack([train, [[1.0000001, 0.0]], [[-1.0000001, 0.0]]]).astype(np.float32)
    query = np.array([[1.0, 0.0]], dtype=np.float32)
    got = ds_histograms(query, train, bins=4, backend=backend)
    np.testing.assert_array_equal(got[0] * 8, [2, 1, 2, 3])
    # bins=50: 0.0 is the edge between bins 24 and 25 -> bin 25
    one = ds_histograms(query, vectors_with_similarity([0.0]), bins=50, backend=backend)
    assert one[0, 25] == 1.0 and one.sum() == 1.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_ds_chunking_and_column_tiles_do_not_change_the_result(backend: str, monkeypatch) -> None:
    q, t = unit_rows(50, 8, 3), unit_rows(333, 8, 4)
    whole = ds_histograms(q, t, backend=backend)
    np.testing.assert_array_equal(ds_histograms(q, t, chunk=1, backend=backend), whole)
    np.testing.assert_array_equal(ds_histograms(q, t, chunk=7, backend=backend), whole)
    # tiny tiles force tiles over the training frames as well (4 of them, the last short)
    monkeypatch.setattr(ds, "_FUSED_TILE_COLS", 100)
    monkeypatch.setattr(ds, "_TORCH_TILE_BYTES", 64 * 4 * 100)
    assert ds._tile_shape(50, 333, None, ds._TORCH_TILE_BYTES) == (50, 100)
    np.testing.assert_array_equal(ds_histograms(q, t, backend=backend), whole)
    np.testing.assert_array_equal(ds_histograms(q, t, chunk=3, backend=backend), whole)


@pytest.mark.skipif(not ds.numba_available(), reason="numba not installed")
def test_numba_kernel_accumulates_sub_histograms() -> None:
    sims = (unit_rows(9, 8, 14) @ unit_rows(301, 8, 15).T).astype(np.float32)  # 301: a tail
    kernel = ds._numba_bin_counts()
    for bins in (1, 5, 50):
        sub = np.zeros((9, 4, bins), np.int32)
        kernel(sims, bins, sub)
        kernel(sims[:, :7], bins, sub)  # accumulates: a second tile adds to the same rows
        expected = np.stack([np.histogram(r, bins=np.linspace(-1, 1, bins + 1))[0] for r in sims])
        expected += np.stack([np.histogram(r, bins=np.linspace(-1, 1, bins + 1))[0] for r in sims[:, :7]])
        np.testing.assert_array_equal(sub.sum(axis=1), expected)


@pytest.mark.skipif(not ds.numba_available(), reason="numba not installed")
def test_shared_kernel_counts_rows_and_columns_past_the_diagonal_square() -> None:
    sims = (unit_rows(6, 8, 21) @ unit_rows(11, 8, 22).T).astype(np.float32)  # 11: a tail of 3
    kernel = ds._numba_bin_counts_shared()
    edges = np.linspace(-1, 1, 6)
    sub, col = np.zeros((6, 4, 5), np.int32), np.zeros((11, 5), np.int32)
    kernel(sims, 5, sub, col, 2, np.empty((8, 16), np.uint8))  # scratch larger than the tile
    np.testing.assert_array_equal(sub.sum(axis=1), np.stack([np.histogram(r, edges)[0] for r in sims]))
    expected_cols = np.stack([np.histogram(c, edges)[0] for c in sims.T])
    expected_cols[:2] = 0  # the diagonal square's columns count for their rows only
    np.testing.assert_array_equal(col, expected_cols)


def test_shared_prefix_rows() -> None:
    z = ds.as_embeddings(unit_rows(10, 4, 23), "z")
    assert ds._shared_prefix_rows(z, z) == 10
    assert ds._shared_prefix_rows(z, z[:4].clone()) == 4  # equal values, another array
    assert ds._shared_prefix_rows(z, z[1:5]) == 0
    assert ds._shared_prefix_rows(z[:3], z) == 0  # fewer queries than training frames


def test_fused_work_items_put_the_most_work_first() -> None:
    # 10 queries, the first 7 shared, blocks of 3: full-width blocks first, then the triangle.
    assert ds._fused_work_items(10, 3, 7) == [(7, 10, False), (0, 3, True), (3, 6, True), (6, 7, True)]
    assert ds._fused_work_items(5, 3, 0) == [(0, 3, False), (3, 5, False)]


@pytest.mark.skipif(not ds.numba_available(), reason="numba not installed")
@pytest.mark.parametrize("n_train", [110, 50, 1])
def test_ds_of_the_training_video_itself_equals_every_similarity_computed(n_train: int, monkeypatch) -> None:
    # Queries that start with the training frames take the symmetric path (half the matmul);
    # the torch backend computes every similarity. Off the edges they must agree exactly, for
    # any tiling: blocks inside one column tile, and blocks taller than the tiles (the
    # diagonal square then spans several column tiles).
    z = unit_rows(150, 8, 40)  # seed 40: no similarity within 5e-6 of an inner edge
    train = z[:n_train]
    ref = ds_histograms(z, train, backend="torch")
    edges = np.linspace(-1, 1, 51)
    # self-similarities a hair above 1 belong in the last bin, where np.histogram drops them
    sims = np.clip(z.astype(np.float64) @ train.T.astype(np.float64), -1, 1)
    assert np.abs(sims[..., None] - edges[1:-1]).min() > 5e-6  # precondition: off the inner edges
    counts = np.stack([np.histogram(r, edges)[0] for r in sims])
    np.testing.assert_array_equal(np.rint(ref.astype(np.float64) * n_train), counts)
    np.testing.assert_array_equal(ds_histograms(z, train, backend="numba"), ref)
    np.testing.assert_array_equal(ds_histograms(z, train, chunk=7, backend="numba"), ref)
    monkeypatch.setattr(ds, "_FUSED_TILE_COLS", 32)
    np.testing.assert_array_equal(ds_histograms(z, train, backend="numba"), ref)
    np.testing.assert_array_equal(ds_histograms(z, train, chunk=70, backend="numba"), ref)
    np.testing.assert_array_equal(ds_histograms(z, train, chunk=3, backend="numba"), ref)


def test_ds_backends_agree_and_bf16_is_close() -> None:
    q, t = unit_rows(40, 32, 5), unit_rows(500, 32, 6)
    ref = ds_histograms(q, t, backend="torch")
    np.testing.assert_array_equal(ds_histograms(q, t), ref)
    bf = ds_histograms(q, t, matmul_dtype="bfloat16")
    np.testing.assert_allclose(bf.sum(axis=1), 1.0, atol=1e-6)
    moved = np.abs(bf - ref).sum(axis=1).mean() / 2
    assert 0 < moved < 0.05


def test_ds_rejects_bad_input() -> None:
    q = unit_rows(3, 4, 7)
    with pytest.raises(ProfilingError, match="L2-normalised"):
        ds_histograms(q * 2, q)
    with pytest.raises(ProfilingError, match="dimension"):
        ds_histograms(q, unit_rows(3, 5, 8))
    with pytest.raises(ProfilingError, match="no frames"):
        ds_histograms(q, np.zeros((0, 4), np.float32))
    with pytest.raises(ProfilingError, match="bins"):
        ds_histograms(q, q, bins=0)
    with pytest.raises(ProfilingError, match="NaN"):
        ds_histograms(np.full((1, 4), np.nan, np.float32), q)
    with pytest.raises(ProfilingError, match="matmul_dtype"):
        ds_histograms(q, q, matmul_dtype="float16")
    assert ds_histograms(np.zeros((0, 4), np.float32), q).shape == (0, 50)


# ----------------------------------------------------------------------------------- JS-D


def test_js_divergence_hand_example_and_properties() -> None:
    p, q = np.array([1.0, 0.0]), np.array([0.5, 0.5])
    # m = (0.75, 0.25): JS = 1/2 log2(4/3) + 1/4 log2(2/3) + 1/4 log2(2)
    expected = 0.5 * math.log2(4 / 3) + 0.25 * math.log2(2 / 3) + 0.25
    assert js_divergence(p, q, eps=1e-15) == pytest.approx(expected, abs=1e-12)
    assert js_divergence(q, p, eps=1e-15) == pytest.approx(expected, abs=1e-12)
    assert js_divergence(q, q) == 0.0
    assert js_divergence([1.0, 0.0], [0.0, 1.0]) == pytest.approx(1.0, abs=1e-8)
    assert js_divergence([2.0, 2.0], [1.0, 1.0]) == 0.0  # normalised first


def test_js_divergence_broadcasts_and_matrix_agrees() -> None:
    rng = np.random.default_rng(9)
    P = rng.random((7, 5))
    P[0, 2] = 0.0  # an empty bin is fine
    Q = rng.random((3, 5))
    one = js_divergence(P, Q[0])
    assert one.shape == (7,)
    M = js_divergence_matrix(P, Q)
    assert M.shape == (7, 3)
    brute = np.array([[js_divergence(a, b) for b in Q] for a in P])
    np.testing.assert_allclose(M, brute, atol=1e-12)
    np.testing.assert_allclose(js_divergence(P[:, None, :], Q[None, :, :]), brute, atol=1e-15)
    assert (M >= 0).all() and (M <= 1).all()
    np.testing.assert_array_equal(np.diag(js_divergence_matrix(P, P)), 0.0)
    with pytest.raises(ProfilingError, match="bins"):
        js_divergence_matrix(P, Q[:, :4])
    with pytest.raises(ProfilingError, match="non-negative"):
        js_divergence([-0.1, 1.1], [0.5, 0.5])


# ---------------------------------------------------------------------- Algorithm 1 and labels

# Six training DS over 3 bins: frames 0-2 near (0.8, 0.1, 0.1), frames 3-5 near (0.1, 0.1, 0.8).
TOY_DS = np.array(
    [
        [0.8, 0.1, 0.1],
        [0.7, 0.2, 0.1],
        [0.8, 0.15, 0.05],
        [0.1, 0.1, 0.8],
        [0.1, 0.2, 0.7],
        [0.2, 0.1, 0.7],
    ]
)


def test_scene_category_profile_algorithm_one() -> None:
    res = scene_category_profile(TOY_DS, typical_frame=0, sigma=0.05, min_members=2)
    np.testing.assert_array_equal(res.members, [0, 1, 2])
    np.testing.assert_allclose(res.profile, TOY_DS[:3].mean(axis=0), atol=1e-15)
    assert not res.fallback_used and res.note.startswith("3 training frames within JS-D < 0.05")
    # sigma so small that only q_c itself qualifies: fall back to the nearest min_members
    res = scene_category_profile(TOY_DS, typical_frame=3, sigma=1e-6, min_members=2)
    assert res.fallback_used and "only 1 training frames" in res.note
    js_to_3 = js_divergence_matrix(TOY_DS, TOY_DS[3:4])[:, 0]
    nearest = int(np.argsort(js_to_3)[1])
    np.testing.assert_array_equal(res.members, sorted([3, nearest]))
    with pytest.raises(ProfilingError, match="outside the training video"):
        scene_category_profile(TOY_DS, typical_frame=6)
    with pytest.raises(ProfilingError, match="sigma"):
        scene_category_profile(TOY_DS, typical_frame=0, sigma=0.0)


def test_choose_typical_frame_is_the_medoid() -> None:
    ds = np.array([[0.5, 0.5, 0.0], [0.7, 0.3, 0.0], [0.6, 0.4, 0.0], [0.0, 0.0, 1.0], [0.0, 0.1, 0.9]])
    ref = np.array([0, 0, 0, 1, 1])
    frame, note = choose_typical_frame(ds, ref, 0)
    assert frame == 2  # 0.6/0.4 lies between the other two category-0 frames
    assert note.startswith("chosen automatically: medoid DS of 3 reference frames of category 0")
    frame, note = choose_typical_frame(ds, ref, 0, max_candidates=2)  # evenly spaced: frames 0, 2
    assert frame == 0 and "subsample of 2" in note  # two candidates tie: the first wins
    assert choose_typical_frame(ds, ref, 1)[0] == 3
    with pytest.raises(ProfilingError, match="no reference frames"):
        choose_typical_frame(ds, ref, 2)


def test_build_profiles_and_label_frames() -> None:
    ref = np.array([0, 0, 0, 1, 1, 1])
    prof = build_profiles(TOY_DS, {0: 0, 1: None}, ref, sigma=0.05, min_members=2)
    assert prof.profiles.shape == (2, 3)
    assert prof.auto_chosen == [False, True]
    assert prof.notes[1].startswith("chosen automatically") and "; " in prof.notes[1]
    labels, div = label_frames(TOY_DS, prof)
    np.testing.assert_array_equal(labels, ref)
    assert div.shape == (6, 2)
    np.testing.assert_array_equal(np.argmin(div, axis=1), labels)
    # argmin on explicit profiles; the tie goes to the lower category
    labels, _ = label_frames(np.array([[0.5, 0.5], [0.9, 0.1], [0.1, 0.9]]), np.array([[0.9, 0.1], [0.1, 0.9]]))
    np.testing.assert_array_equal(labels, [0, 0, 1])
    with pytest.raises(ProfilingError, match="keys 0..C-1"):
        build_profiles(TOY_DS, {0: 0, 2: 3}, ref)
    with pytest.raises(ProfilingError, match="no reference_labels"):
        build_profiles(TOY_DS, {0: None})


def test_ds_pipeline_on_two_clusters() -> None:
    # Training frames in two tight clusters; DS + profiles + labels recover the clusters.
    rng = np.random.default_rng(11)
    centres = np.zeros((2, 16), np.float32)
    centres[0, 0], centres[1, 0] = 1.0, -1.0  # opposite: cross-cluster sims all near -1
    truth = np.repeat([0, 1], [80, 40])  # unequal: DS reflects the share of similar frames
    z = centres[truth] + 0.05 * rng.standard_normal((120, 16)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    ds = ds_histograms(z, z, bins=20)
    prof = build_profiles(ds, {0: 5, 1: None}, truth, sigma=0.05)
    labels, _ = label_frames(ds, prof)
    np.testing.assert_array_equal(labels, truth)


# ------------------------------------------------------------------------- S~ and k-NN


def test_category_similarity_matrix_equals_brute_force() -> None:
    z = unit_rows(12, 6, 13)
    labels = np.array([0, 0, 1, -1, 1, 1, 0, -1, 1, 0, 0, 1])
    got = category_similarity_matrix(z, labels, 3)
    zz = z.astype(np.float64)
    for c1 in range(2):
        for c2 in range(2):
            a, b = zz[labels == c1], zz[labels == c2]
            brute = np.mean([x @ y for x in a for y in b])
            assert got[c1, c2] == pytest.approx(brute, abs=1e-12)
    assert np.isnan(got[2]).all() and np.isnan(got[:, 2]).all()
    np.testing.assert_allclose(got[:2, :2], got[:2, :2].T, atol=1e-15)
    with pytest.raises(ProfilingError, match="n_categories"):
        category_similarity_matrix(z, labels, 1)


def test_anchor_window_frames() -> None:
    frames, labels = anchor_window_frames([0, 3, 10], [2, 0, 1], delta=4, n_frames=12)
    np.testing.assert_array_equal(frames, [0, 1, 2, 3, 4, 5, 6, 7, 10, 11])
    np.testing.assert_array_equal(labels, [2, 2, 2, 0, 0, 0, 0, 0, 1, 1])
    with pytest.raises(ProfilingError, match="0..11"):
        anchor_window_frames([12], [0], 1, 12)


def test_knn_window_labels_votes() -> None:
    # Window frames at angles 0, 10, 20 deg (label 0) and 90, 100 deg (label 1).
    ang = np.deg2rad([0, 10, 20, 90, 100])
    train = np.stack([np.cos(ang), np.sin(ang)], axis=1).astype(np.float32)
    q_ang = np.deg2rad([5, 95, 58])
    queries = np.stack([np.cos(q_ang), np.sin(q_ang)], axis=1).astype(np.float32)
    labels, share = knn_window_labels(queries, train, np.arange(5), np.array([0, 0, 0, 1, 1]), k=3)
    np.testing.assert_array_equal(labels, [0, 1, 1])  # 58 deg: 90, 20, 100 -> two votes for 1
    np.testing.assert_allclose(share, [1.0, 2 / 3, 2 / 3], atol=1e-6)
    # k=2 at 58 deg: neighbours 90 (label 1) and 20 (label 0) tie 1:1; 90 deg is nearer -> 1
    labels, share = knn_window_labels(queries[2:], train, np.arange(5), np.array([0, 0, 0, 1, 1]), k=2)
    assert labels[0] == 1 and share[0] == pytest.approx(0.5)
    with pytest.raises(ProfilingError, match="k: expected"):
        knn_window_labels(queries, train, np.arange(5), np.zeros(5, int), k=6)


def test_unit_embeddings_are_checked_once_and_give_the_same_ds() -> None:
    from annotator.method.ds import UnitEmbeddings, unit_embeddings

    rng = np.random.default_rng(3)
    z = rng.normal(size=(40, 8)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    checked = unit_embeddings(z)
    assert isinstance(checked, UnitEmbeddings)
    np.testing.assert_array_equal(ds_histograms(z[:5], checked, bins=10), ds_histograms(z[:5], z, bins=10))
    with pytest.raises(ProfilingError, match="train_z: embeddings must be L2-normalised"):
        unit_embeddings(z * 2)


# --- nearest centroid and temporal smoothing (beyond the paper) ---------------------------------


def test_class_centroids_are_unit_group_means():
    z = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.6, 0.8]], dtype=np.float32)
    m = labelling.class_centroids(z, np.array([0, 0, 1, -1]), 2)
    np.testing.assert_allclose(m, [[math.sqrt(0.5), math.sqrt(0.5)], [-1.0, 0.0]])
    with pytest.raises(ds.ProfilingError, match=r"categories \[2\] have no reference frames"):
        labelling.class_centroids(z, np.array([0, 0, 1, 1]), 3)
    with pytest.raises(ds.ProfilingError, match="cancel out"):
        labelling.class_centroids(z[[0, 2]], np.array([0, 0]), 1)


def test_centroid_distances_are_half_one_minus_cosine():
    z = np.array([[1.0, 0.0], [0.0, 1.0]], dtype=np.float32)
    d = labelling.centroid_distances(z, np.array([[1.0, 0.0], [-1.0, 0.0]]))
    np.testing.assert_allclose(d, [[0.0, 1.0], [0.5, 0.5]])
    with pytest.raises(ds.ProfilingError, match=r"centroids: expected \(C, 2\)"):
        labelling.centroid_distances(z, np.ones((2, 3)))


def test_smooth_over_time_is_a_centred_mean_with_repeated_ends():
    s = np.array([[0.0], [3.0], [6.0], [9.0]])
    np.testing.assert_allclose(labelling.smooth_over_time(s, 3), [[1.0], [3.0], [6.0], [8.0]])
    np.testing.assert_allclose(labelling.smooth_over_time(s, 1), s)
    for bad in (0, 2, 1.5):
        with pytest.raises(ds.ProfilingError, match="odd number of frames"):
            labelling.smooth_over_time(s, bad)


@pytest.mark.parametrize("n", [1, 2, 5, 40])
@pytest.mark.parametrize("window", [1, 3, 7])
def test_stream_smoother_equals_offline_smoothing_bit_for_bit(n, window):
    scores = np.random.default_rng(n * 10 + window).random((n, 3))
    smoother = labelling.StreamSmoother(window)
    out = [r for r in (smoother.push(s) for s in scores) if r is not None] + smoother.finish()
    assert len(out) == n
    np.testing.assert_array_equal(np.stack(out), labelling.smooth_over_time(scores, window))


def test_smoothing_window_is_the_nearest_odd_frame_count():
    assert labelling.smoothing_window(0, 30) == 1
    assert labelling.smoothing_window(2.0, 15) == 31 and labelling.smoothing_window(1.0, 30) == 31
    assert labelling.smoothing_window(0.5, 10) == 5
    with pytest.raises(ds.ProfilingError, match="fps > 0"):
        labelling.smoothing_window(1.0, 0)


def test_the_compiled_js_kernel_matches_numpy_and_gives_exact_zeros(monkeypatch) -> None:
    import annotator.method.labelling as labelling

    if labelling._numba_js_kernel() is None:
        pytest.skip("numba is not installed: only the numpy path exists")
    rng = np.random.default_rng(3)
    P = rng.random((3000, 50))
    P[5, :10] = 0.0
    Q = np.vstack([P[7], P[2999], rng.random(50)])
    compiled = js_divergence_matrix(P, Q)  # 450,000 terms: the kernel
    monkeypatch.setattr(labelling, "_JS_KERNEL_MIN_TERMS", 10**12)
    plain = js_divergence_matrix(P, Q)  # numpy
    np.testing.assert_allclose(compiled, plain, rtol=0, atol=1e-13)
    assert compiled[7, 0] == 0.0 and compiled[2999, 1] == 0.0  # a row against itself, exactly


def test_build_profiles_in_one_pass_equals_each_category_on_its_own() -> None:
    rng = np.random.default_rng(4)
    ds = rng.random((400, 20)) ** 4
    ds /= ds.sum(axis=1, keepdims=True)
    ref = np.repeat([0, 1, 2, 3], 100)
    built = build_profiles(ds, {0: 10, 1: None, 2: 250, 3: 399}, ref, sigma=0.08, min_members=5)
    for c, frame in enumerate(built.typical_frames):
        alone = scene_category_profile(ds, frame, sigma=0.08, min_members=5)
        np.testing.assert_array_equal(built.profiles[c], alone.profile)
        np.testing.assert_array_equal(built.results[c].members, alone.members)
    assert built.auto_chosen == [False, True, False, False]
    with pytest.raises(ProfilingError, match=r"typical_frame 400 is outside the training video \(0..399\)"):
        build_profiles(ds, {0: 400}, ref)


def test_calibrated_scores_are_one_minus_a_softmax_of_scaled_cosines_plus_biases() -> None:
    from annotator.method.labelling import calibrated_scores, frame_scores

    z = np.array([[1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)]])
    centroids = np.eye(2)
    calibration = np.array([2.0, 0.0, np.log(3.0)])
    got = calibrated_scores(z, centroids, calibration)
    cos = z @ centroids.T
    weights = np.exp(2.0 * cos) * np.array([1.0, 3.0])
    np.testing.assert_allclose(got, 1.0 - weights / weights.sum(axis=1, keepdims=True), rtol=1e-12)
    np.testing.assert_allclose(frame_scores("calibrated", z, centroids=centroids, calibration=calibration), got)
    with pytest.raises(ProfilingError, match="calibration"):
        frame_scores("calibrated", z, centroids=centroids)
    with pytest.raises(ProfilingError, match="C \\+ 1"):
        calibrated_scores(z, centroids, np.zeros(2))


def test_the_calibration_learns_the_bias_a_class_imbalance_calls_for() -> None:
    from annotator.method.labelling import calibrated_scores, fit_centroid_calibration

    # Where the cosines are equal class 1 is three times as common: its bias comes out log(3)
    # above class 0's; frames whose cosines differ are told apart by the scale. Unlabelled frames
    # (-1) take no part.
    a, b, mid = [1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)]
    z = np.array([mid] * 4 + [a] * 20 + [b] * 20)
    labels = np.array([0, 1, 1, 1] + [0] * 20 + [1] * 20)
    calibration = fit_centroid_calibration(z, labels, np.eye(2))
    assert abs((calibration[2] - calibration[1]) - np.log(3.0)) < 0.05
    p = 1.0 - calibrated_scores(z, np.eye(2), calibration)
    assert p[4:24, 0].min() > 0.95 and p[24:, 1].min() > 0.95
    again = fit_centroid_calibration(np.vstack([z, [a] * 5]), np.concatenate([labels, [-1] * 5]), np.eye(2))
    np.testing.assert_allclose(again, calibration, atol=1e-6)
    with pytest.raises(ProfilingError, match="no frame"):
        fit_centroid_calibration(z, np.full(len(z), -1), np.eye(2))
