"""v4's heatmap metrics by apparent blade width on two small synthetic test sets and on the labelled photos.

Run from the repository root: ``.venv/bin/python results/render/metrics_by_width.py`` (about a minute on one core):
renders 2 x 90 images to /tmp (seed 777, 320x240, half of them close-range views; classic and detailed turbines),
evaluates ``companion/data/models/skeleton_cnn_v4.pt`` per width bin (sitl.eval_by_width) and on the 22 labelled
photos (data/real_photos; widths estimated from the landmarks), and writes metrics_by_width.json here.
"""

import json
import os
import time
from pathlib import Path

from companion.perception.checkpoint import load_checkpoint
from sitl.eval_by_width import estimated_width, evaluate_by_width, load_set, synthetic_widths
from sitl.synth_data import write_synthetic_dataset

model = Path("companion/data/models/skeleton_cnn_v4.pt")
if not model.exists():
    model = Path("models/skeleton_cnn_v4.pt")
ck = load_checkpoint(model)
size = (ck.config.input_width_px, ck.config.input_height_px)
out = {"model": str(model), "load_average_1min_start": os.getloadavg()[0], "sets": {}}
t0 = time.process_time()
for name, detailed in (("synthetic_classic_close50", False), ("synthetic_detailed_close50", True)):
    d = Path(f"/tmp/render_eval_{name}")
    ann = write_synthetic_dataset(d, 90, seed=777, close_fraction=0.5, detailed=detailed)
    items = load_set(ann)
    w = synthetic_widths(ann)
    out["sets"][name] = evaluate_by_width(ck, items, [w[it.file_path.name] for it in items])
photos = Path("../shared/data/real-photos")
items = load_set(Path("data/real_photos/annotations.json"), photos)
widths = [estimated_width(it, size) for it in items]
out["sets"]["photos_all_estimated_width"] = evaluate_by_width(ck, items, widths)
out["photo_widths_px"] = {
    it.file_path.name[:40]: None if w is None else round(w, 1) for it, w in zip(items, widths, strict=True)
}
out["cpu_s"] = round(time.process_time() - t0, 1)
out["load_average_1min_end"] = os.getloadavg()[0]
Path("results/render/metrics_by_width.json").write_text(json.dumps(out, indent=2))
for s, bins in out["sets"].items():
    for b, m in bins.items():
        bl = m["blade_line"]
        print(f"{s:30s} {b:9s} n={m['images']:3d} mse={m['mse']:.5f} pck@10={m['landmarks_all']['pck@10']} "
              f"blade found={bl['found']} err={bl['centre_error_median_px']}")
