"""The attention's head split, two exports of one model compared in onnxruntime on the real sample.

"old": one MatMul of [1, M, C] by the per-head blocks [H, C, D] (OpenVINO cannot run it); "new":
MatMul by [C, H·D], Reshape, Transpose (what the exporter writes). Prints the largest output
difference and the graph times, interleaved::

    python benchmarks/attention_head_split.py paper SCAN.bin
"""
import sys
import time
import numpy as np
import torch
from scan.model import ScanModel, FavorCrossAttention
from scan.runtime.config import ScanConfig
from scan.export.onnx_export import export_onnx
from scan.runtime.predictor import Predictor
from scan.runtime.io import read_bin
from scan.runtime.preprocess import preprocess
preset = sys.argv[1]
cfg = ScanConfig.preset(preset)
torch.manual_seed(0)
m = ScanModel(cfg).eval()
export_onnx(m, f"{preset}_new.onnx")
new_heads = FavorCrossAttention.heads_of
def old_heads(self, linear, x):
    h, d = self.heads, self.dim_head
    return torch.matmul(x.unsqueeze(0), linear.weight.reshape(h, d, -1).transpose(1, 2))
FavorCrossAttention.heads_of = old_heads
export_onnx(m, f"{preset}_old.onnx")
FavorCrossAttention.heads_of = new_heads
pts = read_bin(sys.argv[2])
prep = preprocess(pts, cfg)
ps = {k: Predictor(f"{preset}_{k}.onnx", threads=2) for k in ("old", "new")}
outs = {k: p.run_graph(prep.feeds) for k, p in ps.items()}
print("max |diff| old vs new:", {n: float(np.abs(outs['old'][n] - outs['new'][n]).max()) for n in outs['old']})
t = {k: [] for k in ps}
for r in range(12):
    for k in (("old", "new") if r % 2 else ("new", "old")):
        time.sleep(0.1)
        t0 = time.perf_counter()
        ps[k].run_graph(prep.feeds)
        t[k].append((time.perf_counter() - t0) * 1e3)
for k in t:
    print(k, "median ms", np.median(t[k][2:]), "min", min(t[k][2:]))
ratios = [a / b for a, b in zip(t["new"][2:], t["old"][2:])]
print("new/old per repeat median", np.median(ratios))
