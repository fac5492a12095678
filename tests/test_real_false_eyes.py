"""No eye, no track: quarters of the real surgical view that hold none of the annotated limbus (drape, swabs,
instruments, the speculum, vessels on the sclera), each tracked as a 3-frame clip through detect, fit and pose,
give no tracked eye pose. A speculum's wire loop over the drape, boxed by the detector at 0.2-0.3, held a
well-supported ellipse and was tracked in 2 of these 42 crops before the fit weighed the detector's score."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from irisnav.evalreal import PHOTO_CLIP, Tracker
from irisnav.realdata import load_annotations, read_image

REAL = Path(__file__).parent / "data" / "real"


def test_views_of_the_operation_without_the_eye_are_never_tracked() -> None:
    ann = load_annotations(REAL / "surgery.json")
    tracker = Tracker(None)
    crops = tracked = 0
    for e in ann.entries[::3]:
        assert e.limbus is not None
        img = read_image(ann.resolve(e.image))
        h, w = img.shape[:2]
        lim = e.limbus
        for x0, y0 in [(0, h // 2), (w // 2, h // 2), (0, 0), (w - w // 2, 0)]:
            x1, y1 = x0 + w // 2, y0 + h // 2
            if lim.cx + lim.a > x0 and lim.cx - lim.a < x1 and lim.cy + lim.a > y0 and lim.cy - lim.a < y1:
                continue  # some of the limbus is in this quarter
            crop = np.ascontiguousarray(img[y0:y1, x0:x1])
            eye = list(tracker.run([crop] * PHOTO_CLIP, 1.0, 25.0))[-1]
            crops += 1
            tracked += int(eye is not None and eye.tracked)
    assert crops >= 40
    assert tracked == 0, f"{tracked} of {crops} views without the eye tracked"
