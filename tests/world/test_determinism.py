"""Same seed ⇒ same labels and byte-identical images, across two separate processes."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("pybullet")

pytestmark = pytest.mark.sim

PROBE = r"""
import hashlib, json, sys
from a4d_edge.world.generate import ObjectJob, object_spec, object_streams
from a4d_edge.world.labels import label_object
from a4d_edge.world.render import encode_png, render_object_views, render_scene
from a4d_edge.world.scenes import scene_specs, scene_streams

seed = int(sys.argv[1])
out = {"labels": {}, "crops": {}, "scene": None}
for i, kind in enumerate(["ball", "mug", "drawer_cabinet"]):
    job = ObjectJob(i, f"obj{i}", kind, "train")
    spec = object_spec(seed, job)
    out["labels"][kind] = [list(label_object(spec, a)) for a in ("movable", "rollable", "openable", "containable")]
    rgb = render_object_views(spec, object_streams(seed, i)[1], 1)[0]
    out["crops"][kind] = hashlib.sha256(encode_png(rgb)).hexdigest()
frame = render_scene(scene_specs(seed, 0), scene_streams(seed, 0)[1])[0]
out["scene"] = [hashlib.sha256(frame.rgb.tobytes()).hexdigest(), frame.boxes]
print("RESULT " + json.dumps(out, sort_keys=True))
"""


def run_probe(seed: int, env: dict) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, str(seed)], capture_output=True, text=True, timeout=120,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def test_same_seed_same_labels_and_image_bytes_across_processes(repo_env):
    a, b = run_probe(5, repo_env), run_probe(5, repo_env)
    assert a == b
    assert len(set(a["crops"].values())) == 3  # three different objects, three different images
    c = run_probe(6, repo_env)
    assert c["crops"] != a["crops"] and c["scene"][0] != a["scene"][0]
