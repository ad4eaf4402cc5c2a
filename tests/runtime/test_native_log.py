"""Only decoder messages refuse a frame (docs/runtime.md, "Decoding what was declared").

fd 2 is shared by every thread of the runtime process: while a JPEG decodes under the
capture lock, onnxruntime, OpenVINO or Zenoh may write there too. Those lines must be
logged and never make a valid JPEG ``bad_image`` (a thread writing an onnxruntime-style
line every 3 ms would otherwise get most valid JPEGs refused), while a
corrupt JPEG is still refused in the same noise. The message formats are checked against
what OpenCV's bundled libjpeg-turbo, libpng and imgcodecs really print, provoked here.
``tests/runtime/test_bounded.py`` has the test without noise (corrupt refused, nothing raw
on stderr). Every script runs in its own process: the capture repoints fd 2.
"""

import json
import subprocess
import sys

import pytest

from a4d_edge.runtime.native_log import decoder_source
from helpers.runtime import run_json_script

pytestmark = pytest.mark.lean

# Decodes that make the bundled decoders print; each line they print is listed under the
# source it must be classified as.
PROVOKE_SCRIPT = r"""
import json, os, zlib
import numpy as np, cv2
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING)  # as native_log.install() sets it
rng = np.random.default_rng(0)
img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (0, 0), 3)
jpg = cv2.imencode(".jpg", img)[1].tobytes()
png = cv2.imencode(".png", img)[1].tobytes()
sos = jpg.find(b"\xff\xda")
def chunk(kind, data):
    return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")
bad_text = chunk(b"tEXt", b"k\x00v")
bad_text = bad_text[:-1] + bytes([bad_text[-1] ^ 1])
marker = bytearray(jpg); marker[sos + 200:sos + 202] = b"\xff\xd3"
cases = {
    "libjpeg": [jpg[: len(jpg) // 2] + b"\xff\xd9",            # truncated, end marker appended
                jpg[:sos] + b"\x00\x00\x00" + jpg[sos:],         # extraneous bytes before a marker
                bytes(marker)],                                  # an RST marker inside the scan
    "libpng": [png[:29] + bytes([png[29] ^ 0xFF]) + png[30:],   # IHDR CRC error
               png[: len(png) // 2],                            # truncated
               png[:33] + bad_text + png[33:]],                 # ancillary chunk CRC: a warning
    "opencv": [png[:8] + png[33:]],                             # no IHDR first
}
out = {}
for source, datas in cases.items():
    for data in datas:
        os.write(2, b"=== case\n")
        cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
print(json.dumps(list(cases)))
"""


def test_decoder_source_matches_what_the_bundled_decoders_print(tmp_path):
    r = subprocess.run([sys.executable, "-c", PROVOKE_SCRIPT], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sources = json.loads(r.stdout.strip().splitlines()[-1])
    per_case: list[list[str]] = []
    for line in r.stderr.splitlines():
        if line == "=== case":
            per_case.append([])
        elif line.strip():
            per_case[-1].append(line)
    expected = [s for s in sources for _ in range(3 if s != "opencv" else 1)]
    assert len(per_case) == len(expected), r.stderr
    for want, lines in zip(expected, per_case, strict=True):
        assert lines, (want, r.stderr)  # every provoked decode printed something ...
        for line in lines:  # ... and every line it printed is recognised as its decoder's
            assert decoder_source(line) == want, (want, line)
    # what the libraries of the same process print is not a decoder's
    for line in ("[W:onnxruntime:, session_state.cc:1166 VerifyEachNodeIsAssignedToAnEp] some node not assigned",
                 "2025-01-01T00:00:00.000000Z  WARN ThreadId(12) zenoh_transport::unicast: link closed",
                 "[ WARN:0@1.5] global ocl.cpp:123 haveOpenCL OpenCL is not available",
                 "[ WARNING ] openvino: the device CPU does not support f16", "Segment of corrupt data: 12 bytes",
                 "/usr/lib/python3/warnings.py:1: UserWarning: JPEG is deprecated"):
        assert decoder_source(line) is None, line
    # a decoder line behind another thread's unterminated write is still the decoder's
    assert decoder_source("[W:onnxruntime:, x.cc:1] partialCorrupt JPEG data: premature end of data segment") \
        == "libjpeg"
    assert decoder_source("libpng warning: iCCP: known incorrect sRGB profile") == "libpng"
    assert decoder_source("[ WARN:0@0.1] global /io/opencv/modules/imgcodecs/src/loadsave.cpp (1234) imdecode_ x") \
        == "opencv"


NOISE_SCRIPT = r"""
import json, logging, os, threading, time
import numpy as np, cv2
logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
from a4d_edge.runtime import native_log
from a4d_edge.runtime.intake import FrameLimits, frame_from_sample
from a4d_edge.errors import InputRejected
cap = native_log.install()
rng = np.random.default_rng(0)
img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
jpg = cv2.imencode(".jpg", img)[1].tobytes()
corrupt = jpg[: len(jpg) // 2] + b"\xff\xd9"
NOISE = b"[W:onnxruntime:, session_state.cc:1166 VerifyEachNodeIsAssignedToAnEp] some node not assigned\n"
out = {"direct": None, "valid": {}, "corrupt": {}, "noise_written": 0}

# 1. deterministic: another thread writes while the decode holds the lock
with native_log.decoding("libjpeg") as lines:
    t = threading.Thread(target=os.write, args=(2, NOISE)); t.start(); t.join()
    cv2.imdecode(np.frombuffer(corrupt, np.uint8), cv2.IMREAD_UNCHANGED)
out["direct"] = list(lines)

# 2. the audit's case: a thread writing every 3 ms during 200 valid and 20 corrupt decodes
stop = threading.Event()
def noisy():
    while not stop.is_set():
        os.write(2, NOISE)
        out["noise_written"] += 1
        time.sleep(0.003)
th = threading.Thread(target=noisy, daemon=True); th.start()
deadline = time.monotonic() + 60
for i in range(220):
    if time.monotonic() > deadline:
        break
    name, data = ("corrupt", corrupt) if i % 11 == 10 else ("valid", jpg)
    try:
        frame_from_sample("c", data, "image/jpeg", None, FrameLimits()); k = "served"
    except InputRejected as e:
        k = e.kind
    out[name][k] = out[name].get(k, 0) + 1
stop.set(); th.join()
native_log.uninstall()  # drains the pipe: every line written is counted
out["counts"] = cap.snapshot()
print(json.dumps(out))
"""


def test_noise_from_another_thread_never_refuses_a_valid_jpeg(tmp_path):
    out, stderr = run_json_script(NOISE_SCRIPT, tmp_path)
    # the decode's own warning is returned, the other thread's line is not
    assert len(out["direct"]) == 1 and out["direct"][0].startswith("Corrupt JPEG data"), out["direct"]
    assert out["valid"] == {"served": 200}, out
    assert out["corrupt"] == {"bad_image": 20}, out
    assert out["noise_written"] > 50, out  # the noise ran throughout
    by_source = out["counts"]["by_source"]
    # every noise line went through logging as "native"; the 21 decoder warnings as libjpeg
    assert by_source.get("native", 0) >= out["noise_written"] + 1, out
    assert by_source.get("libjpeg") == 21, out
    assert "some node not assigned" in stderr  # ... logged, rate-limited
    raw = [ln for ln in stderr.splitlines() if ln.strip() and not ln[:4].isdigit()]
    assert raw == [], raw[:5]
