"""The demo's annotated frames and the order of its story, without starting its processes.

The annotation is checked on pixels: every label panel is inside the picture, no two overlap,
and nothing is drawn outside the boxes and the panels (an outline drawn with another advance
width than the text, or a label drawn twice, leaves glyphs there). The story is fed the peer's
status and the runtime's ack in the order they can arrive on the wire (the ack first) and must
tell them in the order they happened.
"""

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
NAMES = ["supportable", "stackable", "movable", "liftable", "graspable", "traversable"]


def _msg(boxes, version=1):
    rng = np.random.default_rng(3)
    crops = []
    for box in boxes:
        p = [round(float(x), 2) for x in rng.random(len(NAMES))]
        crops.append({"box": box, "prob": p, "uncertain": [0.3 < x < 0.7 for x in p]})
    return {"names": NAMES, "bundle": {"version": version}, "crops": crops}


def _overlap(a, b):
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def test_one_panel_per_box_inside_the_picture_and_none_overlapping():
    from a4d_edge.apps.demo import place_labels

    # a crowded scene: small boxes next to each other, one at each corner
    boxes = [(57, 97, 250, 267), (310, 78, 565, 375), (194, 327, 222, 353), (232, 300, 250, 320),
             (240, 330, 262, 350), (0, 0, 30, 30), (610, 450, 639, 479), (0, 450, 40, 479)]
    sizes = [(120, 50)] * len(boxes)
    rects = place_labels(boxes, sizes, 640, 480)
    assert len(rects) == len(boxes)
    for r, (w, h) in zip(rects, sizes, strict=True):
        assert min(r[0], r[1]) >= 0 and r[2] <= 640 and r[3] <= 480 and (r[2] - r[0], r[3] - r[1]) == (w, h)
    for i, a in enumerate(rects):
        for b in rects[i + 1:]:
            assert not _overlap(a, b), (a, b)


def test_annotated_frame_draws_only_boxes_and_their_panels():
    import cv2

    from a4d_edge.apps import demo

    boxes = [[57, 97, 250, 267], [310, 78, 565, 375], [194, 327, 222, 353], [232, 300, 250, 320]]
    msg = _msg(boxes)
    bg = (100, 120, 40)  # RGB, a colour none of the drawing uses
    img = np.zeros((480, 640, 3), np.uint8)
    img[:] = bg
    out = demo.annotate(img, msg, highlight="traversable")
    drawn = np.any(out != np.array(bg[::-1], np.uint8), axis=2)
    allowed = np.zeros_like(drawn)
    for x0, y0, x1, y1 in boxes:  # the box outline (thickness 2, antialiasing off)
        allowed[max(0, y0 - 2):y1 + 3, max(0, x0 - 2):x1 + 3] = True
        allowed[y0 + 2:y1 - 1, x0 + 2:x1 - 1] = False
    lh, _ = demo.line_metrics()
    footer = "bundle v1  (synthetic world)"
    fw = cv2.getTextSize(footer, demo.FONT, demo.FONT_SCALE, 1)[0][0] + 8
    allowed[480 - lh - 4:, :fw] = True
    # the panels: recomputed as annotate lays them out, each one filled dark and framed
    sizes = []
    for c in msg["crops"]:
        order = [5] + [int(i) for i in np.argsort(-np.asarray(c["prob"]), kind="stable") if i != 5]
        lines = [f"{NAMES[i]} {c['prob'][i]:.2f}{'?' if c['uncertain'][i] else ''}" for i in order[:3]]
        sizes.append((max(cv2.getTextSize(t, demo.FONT, demo.FONT_SCALE, 1)[0][0] for t in lines) + 8,
                      lh * len(lines) + 4))
    rects = demo.place_labels([tuple(b) for b in boxes], sizes, 640, 480, [(0, 480 - lh - 4, fw, 480)])
    for x0, y0, x1, y1 in rects:
        panel = out[y0 + 1:y1 - 1, x0 + 1:x1 - 1]
        assert (panel == np.array(demo.PANEL_BG, np.uint8)).all(axis=2).mean() > 0.5, "a panel is mostly dark"
        assert (panel.min(axis=2) > 200).any(), "a panel carries white text"
        allowed[y0:y1, x0:x1] = True
    stray = drawn & ~allowed
    assert not stray.any(), f"{int(stray.sum())} pixels drawn outside the boxes and their panels"


class _Opts:
    affordance = "traversable"
    robot = "demo"
    quiet = True


def _status(recent, labels=20):
    return {"learning": {"targets": {"traversable": {"labels": labels, "needed": 16, "positive": 5}}},
            "store": {"crops": 100}, "bundles": {"recent": recent, "current": {"version": 1}}}


def _story():
    from a4d_edge.apps.demo import Narrator

    return Narrator(_Opts())  # the story alone: no processes, no model folder


def _index(lines, text):
    hits = [i for i, line in enumerate(lines) if text in line]
    assert hits, (text, lines)
    return hits[0]


def test_story_tells_candidate_verdict_push_then_the_runtimes_acceptance():
    d = _story()
    refused = {"affordance": "traversable", "version": 2, "verdict": "insufficient_evidence", "accepted": False,
               "learner": "prototype", "labels": {"n": 16, "n_pos": 3},
               "evidence": "insufficient_evidence: 3+13 objects"}
    d.tell(_status([refused], labels=16))
    # the runtime's ack of v2 overtakes the peer's status that names the accepted candidate
    d.ack_received({"version": 2, "accepted": True, "reason": "ok", "detail": "", "active": {"version": 2}})
    d.tell(_status([refused]))  # a status read before the peer's new one: the ack waits
    assert not any("runtime:" in line for line in d.story.lines), d.story.lines
    accepted = {**refused, "verdict": "accepted", "accepted": True, "labels": {"n": 24, "n_pos": 6},
                "evidence": "accepted: balanced accuracy 0.77, lower bound 0.60 over 18+48 objects"}
    d.tell(_status([refused, accepted], labels=24))
    lines = d.story.lines
    first = _index(lines, "candidate 'traversable' for bundle v2 (prototype learner, 16 labels")
    assert _index(lines, "gate verdict: insufficient_evidence") > first
    cand = _index(lines, "24 labels, 6 positive")
    verdict = _index(lines, "gate verdict: accepted")
    push = _index(lines, "signed bundle v2 pushed")
    ack = _index(lines, "runtime: bundle v2 ACCEPTED")
    assert first < cand < verdict < push < ack, lines
    assert len([line for line in lines if "runtime:" in line]) == 1


def test_an_ack_without_its_candidate_is_told_at_the_end():
    d = _story()
    d.ack_received({"version": 7, "accepted": False, "reason": "not_newer", "detail": "v7 is not newer",
                    "active": {"version": 7}})
    d.tell(None)
    assert not any("runtime:" in line for line in d.story.lines)
    d.tell(None, final=True)
    assert any("runtime: bundle v7 refused (not_newer" in line for line in d.story.lines), d.story.lines


class _Bytes:
    def __init__(self, data: bytes):
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, payload: bytes, attachment: bytes | None = None):
        self.payload, self.attachment = _Bytes(payload), (_Bytes(attachment) if attachment is not None else None)


def test_the_listener_writes_frames_on_its_own_thread_never_on_the_callers(tmp_path, monkeypatch):
    """A Zenoh callback only hands a frame to the writer: the PNG is written by the listener's worker thread,
    with the story's counters under its lock; close() drains the writer, and frames_to_save bounds the frames."""
    import json
    import threading

    import cv2

    from a4d_edge.apps.demo import listener as L

    written_on: list[str] = []
    real_imwrite = cv2.imwrite

    def imwrite(path, img):
        written_on.append(threading.current_thread().name)
        return real_imwrite(path, img)

    monkeypatch.setattr(cv2, "imwrite", imwrite)
    story, acks = L.StoryLog(), []
    lst = L.DemoListener("demo", "front", "traversable", tmp_path, frames_to_save=2, save_every_s=0.0,
                         story=story, on_ack=acks.append)
    ok, jpeg = cv2.imencode(".jpg", np.full((480, 640, 3), 90, np.uint8))
    assert ok
    for seq in range(5):
        lst._on_image(_Sample(jpeg.tobytes(), json.dumps({"seq": seq}).encode()))
        lst._on_affordance(_Sample(json.dumps({**_msg([[10, 10, 200, 200]]), "seq": seq}).encode()))
    lst._on_ack(_Sample(json.dumps({"version": 2}).encode()))
    lst._on_uncertain(_Sample(b""))
    lst.close(timeout=30)
    saved = lst.saved
    assert len(saved) == 2 and all(Path(f).read_bytes()[:4] == b"\x89PNG" for f in saved), saved
    assert written_on == ["demo-frames"] * 2, written_on
    assert story.messages == 5 and story.versions == [1] and story.uncertain_seen == 1 and acks == [{"version": 2}]
