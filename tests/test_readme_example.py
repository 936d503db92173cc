"""The README's prediction example with a shipped model runs as written, on a fresh install,
and its shipped model predicts: the decoded object mask overlaps the simulator's truth."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _example(marker: str) -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    found = [b for b in blocks if marker in b]
    assert len(found) == 1, f"README.md: expected one python block with {marker!r}"
    return found[0]


def test_the_shipped_model_example_runs_and_predicts_the_object():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_example('cj.load("cpu-residual")'), "README.md", "exec"), {})
    m = re.search(r"object mask IoU at 0 s and 1 s: ([\d.]+) ([\d.]+)", out.getvalue())
    assert m, out.getvalue()
    iou_0, iou_1 = float(m[1]), float(m[2])
    # the model card's held-out object IoU is 0.80 at t_0 and 0.57 at 1 s (64 trajectories);
    # 4 new pushes scatter around that, and a broken model or pipeline gives ~0 (an empty mask)
    assert iou_0 > 0.6 and iou_1 > 0.3, (iou_0, iou_1)
