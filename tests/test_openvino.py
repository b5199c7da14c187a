"""The exported file runs unmodified on OpenVINO (the optional ``openvino`` extra), as onnxruntime runs it.

The oracle is onnxruntime on the same file and the same pre-processed arrays. Skipped, with the
reason in the summary, when OpenVINO is not installed (``pip install -e '.[openvino]'``).
"""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from scan.runtime.preprocess import preprocess

def test_no_matmul_by_a_batched_constant(exported_small) -> None:
    """No MatMul multiplies by a constant of rank > 2 (OpenVINO's FullyConnected cannot run it)."""
    proto = onnx.load(str(exported_small.onnx_path))
    consts = {t.name: len(t.dims) for t in proto.graph.initializer}
    consts.update({n.output[0]: len(n.attribute[0].t.dims) for n in proto.graph.node
                   if n.op_type == "Constant" and n.attribute and n.attribute[0].type == onnx.AttributeProto.TENSOR})
    batched = [n.name for n in proto.graph.node if n.op_type == "MatMul" and consts.get(n.input[1], 0) > 2]
    assert batched == []


def test_openvino_agrees_with_onnxruntime(exported_small, predictor, small_scans) -> None:
    ov = pytest.importorskip("openvino", reason="OpenVINO not installed (pip install -e '.[openvino]'): "
                                                "the exported graph was not run on it")
    # f32: on CPUs with AMX or AVX-512 BF16 OpenVINO computes in bf16 unless told otherwise (1e-3 off).
    compiled = ov.Core().compile_model(str(exported_small.onnx_path), "CPU",
                                       {"INFERENCE_NUM_THREADS": 2, "INFERENCE_PRECISION_HINT": "f32"})
    for points in small_scans[:2]:
        prep = preprocess(points, predictor.config)
        want = predictor.run_graph(prep.feeds)
        result = compiled(prep.feeds)
        got = {out.get_any_name(): result[out] for out in compiled.outputs}
        assert set(got) == set(want)
        for name in want:
            assert got[name].shape == want[name].shape, name
            np.testing.assert_allclose(got[name], want[name], atol=1e-4, rtol=0, err_msg=name)
        agree = (got["semantic_logits"].argmax(1) == want["semantic_logits"].argmax(1)).mean()
        assert agree >= 0.9999
