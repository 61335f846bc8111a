"""CPU per frame of decoding one 1920x1080 JPEG to the 480x272 network input, per decoder; not a test.

    python tests/bench_decode.py [REPEATS]

A rendered 1920x1080 frame of the bench site at JPEG quality 80; OpenCV's full decode (then INTER_AREA),
its reduced decodes (libjpeg DCT scaling: IMREAD_REDUCED_COLOR_2/4, then INTER_AREA, as the replay does),
Pillow's draft mode (the same scaling) and OpenCV's RGB output flag, three rounds of REPEATS decodes each,
one thread, process CPU time (reco_monitor/RESULTS.md, "Fleet scale").
"""
import io
import sys
import time
import cv2
import numpy as np
from PIL import Image
cv2.setNumThreads(1)
from reco.data.synthetic import SyntheticWorld
img = SyntheticWorld("intersection-a", image_size=(1920, 1080), seed=21).render(3.0).image
data = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
print("jpeg bytes", len(data), "PIL", Image.__version__, "cv2", cv2.__version__)
buf = np.frombuffer(data, np.uint8)
target = (480, 272)

def cv_full():
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, target, interpolation=cv2.INTER_AREA)

def cv_reduced(n, flag):
    def f():
        bgr = cv2.imdecode(buf, flag)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return cv2.resize(rgb, target, interpolation=cv2.INTER_AREA)
    return f

def cv_reduced4_rgb():  # OpenCV 4.x/5.x: IMREAD_COLOR_RGB decodes straight to RGB
    rgb = cv2.imdecode(buf, cv2.IMREAD_REDUCED_GRAYSCALE_4 | cv2.IMREAD_COLOR_RGB)
    return cv2.resize(rgb, target, interpolation=cv2.INTER_AREA)

def pil_draft():
    im = Image.open(io.BytesIO(data))
    im.draft("RGB", (480, 270))
    return cv2.resize(np.asarray(im.convert("RGB")), target, interpolation=cv2.INTER_AREA)

cases = {"cv2 full decode + INTER_AREA": cv_full, "cv2 IMREAD_REDUCED_COLOR_2": cv_reduced(2, cv2.IMREAD_REDUCED_COLOR_2),
         "cv2 IMREAD_REDUCED_COLOR_4": cv_reduced(4, cv2.IMREAD_REDUCED_COLOR_4), "PIL draft 1/4": pil_draft}
if hasattr(cv2, "IMREAD_COLOR_RGB"):
    cases["cv2 REDUCED_4 | IMREAD_COLOR_RGB"] = cv_reduced4_rgb
a = cv_reduced(4, cv2.IMREAD_REDUCED_COLOR_4)(); b = pil_draft()
print("PIL vs cv2 reduced-4 max abs diff", int(np.abs(a.astype(int) - b.astype(int)).max()), "mean", float(np.abs(a.astype(int) - b.astype(int)).mean()))
if "cv2 REDUCED_4 | IMREAD_COLOR_RGB" in cases:
    c = cv_reduced4_rgb(); print("RGB flag vs BGR+cvtColor equal:", bool(np.array_equal(a, c)))
reps = int(sys.argv[1]) if len(sys.argv) > 1 else 60
for rnd in range(3):
    for name, f in cases.items():
        f()
        t = time.process_time()
        for _ in range(reps):
            f()
        print(f"round {rnd} {name:<36} {1000 * (time.process_time() - t) / reps:6.2f} ms CPU", flush=True)
