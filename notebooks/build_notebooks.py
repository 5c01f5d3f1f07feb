"""Writes the walkthrough notebooks from the cell sources below (so reviews diff Python, not JSON).

    python notebooks/build_notebooks.py      # rewrites notebooks/*.ipynb (outputs empty)
"""
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

QUICKSTART = [
    ("md", """# ftjax quickstart: synthetic forest → NDT-TM map → ForestTrav features → labels

Everything here runs on the embedded synthetic forest, on a laptop CPU. Set `FTJAX_NOTEBOOK_SMALL=1` (CI does)
for a tiny scene that runs in about a minute; unset it for a 20 s drive through a 40 × 40 m forest."""),
    ("code", """import os, time
import numpy as np
import ftjax
import ftjax.runtime
ftjax.runtime.configure_cpu()   # before any JAX operation: a second CPU device walks the rays while the map updates
from ftjax import sim
from ftjax.mapping import MapParams, new_map, integrate, voxel_table, local_window
from ftjax.features import extract_features, feature_set

SMALL = os.environ.get("FTJAX_NOTEBOOK_SMALL") == "1"
SIZE, DURATION, STRIDE = ((10.0, 10.0), 0.5, 8) if SMALL else ((40.0, 40.0), 20.0, 1)"""),
    ("md", """## 1. A synthetic forest and a simulated drive
A seeded scene (terrain, trunks, branches, logs, rocks, permeable grass and shrubs) and the paper's platform:
a VLP-16 tilted 45° on a mount rotating at 2 Hz, on a small tracked robot that sometimes collides."""),
    ("code", """world = sim.make_world(seed=0, density=1.0, size=SIZE)
path = sim.plan_path(world, seed=0, duration=DURATION)
rec = sim.simulate(world, path, duration=DURATION, seed=0)
rays = sim.recording_rays(rec)
print(f"{rec.n_scans} scans, {len(rays)} returns, {int(rays.return_number.sum())} secondary returns")
print("collision states:", np.unique(rec.drive.states, return_counts=True))"""),
    ("md", """## 2. The NDT-TM voxel map (OHM semantics)
`integrate` is pure: it returns a new map. The default ordering is `batched` (GPU-like: all misses of a batch,
then all hits); `ordering="exact"` reproduces OHM's CPU mapper bit for bit."""),
    ("code", """params = MapParams(exclude_origin=True)      # ohmpop defaults; exclude-origin as with dual returns
keep = np.arange(0, len(rays), STRIDE)   # small mode maps every STRIDE-th ray (a secondary ray carries its origin)
sub = ftjax.mapping.RayBatch(rays.origins[keep], rays.samples[keep], rays.intensity[keep],
                             rays.return_number[keep], rays.time[keep])
t0 = time.perf_counter()
m = integrate(new_map(params), sub)
print(f"{len(sub)} rays in {time.perf_counter() - t0:.1f} s; stats: {m.stats}")
table = voxel_table(m)
print(len(table["key"]), "touched voxels; occupied:", int((table["occ"] >= 0).sum()))"""),
    ("md", """## 3. ForestTrav features
The 13 `ohm_mr` features in the reference model's input order, for voxels with at least 3 samples."""),
    ("code", """cloud = extract_features(m, min_count=3)
names = feature_set("ohm_mr")
X = cloud.select(names).features
print(cloud.features.shape, "->", X.shape)
for n, col in zip(names, X.T):
    print(f"{n:28s} mean {col.mean():10.4f}  std {col.std():10.4f}")"""),
    ("md", """## 4. Ground truth and a local window
The simulator knows every object's class, so the voxels can be checked against it; `local_window` cuts the map
around a pose as the online pipeline does."""),
    ("code", """gt = world.traversable(cloud.coords)
print(f"traversable share of featured voxels: {gt.mean():.2f}")
centre = rec.drive.positions[len(rec.drive.positions) // 2]
w = local_window(m, centre, np.array([3.0, 3.0, 2.0]))
print("window voxels:", len(voxel_table(w)["key"]))"""),
]


def build(cells, name):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
    nbf.write(nb, HERE / name)


if __name__ == "__main__":
    build(QUICKSTART, "01_quickstart.ipynb")
