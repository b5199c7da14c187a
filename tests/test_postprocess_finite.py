"""The finiteness guarantee of a contract v3 graph's outputs: the graph's probability (the largest
softmax value of each point's logits, computed by onnxruntime) vouches for the logits, so the
post-processing tests the probability and only the logits rows it reads. Checked here against
onnxruntime itself (a graph with the bundled model's Softmax, ReduceMax and ArgMax nodes) and
against the numpy path, which tests every logit."""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper  # noqa: E402

from scan.runtime.config import ScanConfig  # noqa: E402
from scan.runtime.postprocess import postprocess  # noqa: E402

C = 19
CFG = ScanConfig(min_instance_points=1, instance_min_score=0.0, small_instance_points=0)


@pytest.fixture(scope="module")
def head():
    """A session running the bundled model's output head on given logits: (argmax int64[N],
    probability float32[N]) = ArgMax, ReduceMax(Softmax(axis 1)), opset 18 as exported."""
    nodes = [helper.make_node("Identity", ["x"], ["logits"]),
             helper.make_node("Softmax", ["logits"], ["softmax"], axis=1),
             helper.make_node("ReduceMax", ["softmax", "axes"], ["probability"], keepdims=0),
             helper.make_node("ArgMax", ["logits"], ["argmax"], axis=1, keepdims=0, select_last_index=0)]
    graph = helper.make_graph(
        nodes, "head", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", C])],
        [helper.make_tensor_value_info("argmax", TensorProto.INT64, ["N"]),
         helper.make_tensor_value_info("probability", TensorProto.FLOAT, ["N"])],
        initializer=[helper.make_tensor("axes", TensorProto.INT64, [1], [1])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return lambda logits: session.run(["argmax", "probability"], {"x": logits})


def poisoned_rows(rng, value):
    """float32[*, C] rows with ``value`` at every position, at several positions and everywhere."""
    rows = []
    for pos in range(C):
        r = rng.normal(0.0, 3.0, C).astype(np.float32)
        r[pos] = value
        rows.append(r)
    for k in (2, 5, C - 1, C):
        r = rng.normal(0.0, 3.0, C).astype(np.float32)
        r[rng.choice(C, k, replace=False)] = value
        rows.append(r)
    return np.stack(rows)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nan_or_inf_logit_makes_the_probability_non_finite(head, value):
    rng = np.random.default_rng(3)
    rows = poisoned_rows(rng, value)
    # Between finite rows and in a long batch, so that onnxruntime's vector loops see them at every lane.
    logits = np.concatenate([rng.normal(size=(7, C)).astype(np.float32), rows] * 9)
    _, prob = head(logits)
    assert np.isnan(prob[~np.isfinite(logits).all(axis=1)]).all()
    assert np.isfinite(prob[np.isfinite(logits).all(axis=1)]).all()
    mixed = rng.normal(size=(3, C)).astype(np.float32)
    mixed[:, 4], mixed[:, 11] = value, -np.inf
    assert np.isnan(head(mixed)[1]).all()


def test_minus_inf_logit_leaves_argmax_and_probability_right(head):
    rng = np.random.default_rng(4)
    rows = poisoned_rows(rng, -np.inf)[:-1]  # one finite logit at least
    argmax, prob = head(rows)
    assert np.array_equal(argmax, np.argmax(rows, axis=1))
    e = np.exp(rows.astype(np.float64) - rows.max(axis=1, keepdims=True))
    np.testing.assert_allclose(prob, (e / e.sum(axis=1, keepdims=True)).max(axis=1), rtol=1e-6)
    assert np.isnan(head(np.full((1, C), -np.inf, np.float32))[1]).all()  # no finite logit at all


def scan(rng, n=400):
    """Points in two clusters of cars around two heatmap cells, logits, offsets, heatmap, cells."""
    centres = np.array([[0.4, 0.4], [8.4, 0.4]], np.float32)
    xy = centres[rng.integers(0, 2, n)] + rng.normal(0.0, 0.5, (n, 2)).astype(np.float32)
    xyz = np.concatenate([xy, rng.uniform(-2.0, 1.0, (n, 1)).astype(np.float32)], axis=1)
    logits = rng.normal(0.0, 1.0, (n, C)).astype(np.float32)
    logits[:, 0] += 1.5  # mostly cars, some other classes for the vote to change
    off = np.zeros((n, 2), np.float32)  # each point votes where it lies
    w, h = CFG.bev_shape
    coords = np.array([[w // 2, h // 2], [w // 2 + 10, h // 2]], np.int64)
    return xyz, logits, off, np.float32([0.9, 0.8]), coords


def run(xyz, logits, off, heat, coords, head=None):
    given = {} if head is None else dict(zip(("semantic_argmax", "semantic_probability"), head(logits)))
    return postprocess(xyz, logits, off, heat, coords, CFG, **given)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_bad_logit_read_by_the_numpy_path_is_an_error(value):
    xyz, logits, off, heat, coords = scan(np.random.default_rng(5))
    logits[17, 3] = value
    with pytest.raises(ValueError, match=f"semantic_logits: 1 of {logits.size} values are NaN or infinite"):
        run(xyz, logits, off, heat, coords)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nan_or_inf_logit_of_a_v3_graph_is_the_same_error(head, value):
    xyz, logits, off, heat, coords = scan(np.random.default_rng(6))
    logits[[5, 200], [0, 18]] = value
    with pytest.raises(ValueError, match=f"semantic_logits: 2 of {logits.size} values are NaN or infinite"):
        run(xyz, logits, off, heat, coords, head)


def test_non_finite_probability_alone_is_named():
    xyz, logits, off, heat, coords = scan(np.random.default_rng(7))
    prob = np.full(xyz.shape[0], 0.5, np.float32)
    prob[3] = np.nan
    with pytest.raises(ValueError, match="semantic_probability: 1 of 400 values are NaN or infinite"):
        postprocess(xyz, logits, off, heat, coords, CFG, semantic_argmax=np.argmax(logits, axis=1),
                    semantic_probability=prob)


def test_minus_inf_logit_of_a_v3_graph(head):
    xyz, logits, off, heat, coords = scan(np.random.default_rng(8))
    first = run(xyz, logits, off, heat, coords, head)
    before = np.argmax(logits, axis=1) + 1
    changed = np.flatnonzero(first.semantic != before)
    unchanged = np.flatnonzero(first.semantic == before)
    assert changed.size and unchanged.size  # the vote changed some classes, not all
    # A -inf logit in a row the post-processing does not read gives what the lowest finite logit
    # gives (its softmax term is 0 either way): the graph's argmax and probability are right.
    rows = unchanged[:20]
    cols = (np.argmax(logits[rows], axis=1) + 1) % C
    lowest, poisoned = logits.copy(), logits.copy()
    lowest[rows, cols] = -np.finfo(np.float32).max
    poisoned[rows, cols] = -np.inf
    reference = run(xyz, lowest, off, heat, coords, head)
    out = run(xyz, poisoned, off, heat, coords, head)
    for field in ("semantic", "instance", "centroids", "scores", "confidence"):
        assert np.array_equal(getattr(out, field), getattr(reference, field)), field
    # In a row whose class the vote changed, the logits are read: the error names them.
    poisoned[changed[0], 7] = -np.inf
    with pytest.raises(ValueError, match=f"semantic_logits: 21 of {logits.size} values are NaN or infinite"):
        run(xyz, poisoned, off, heat, coords, head)
