"""Fit pieces made for real limbi: the integro-differential limbus search, the box agreement that ranks and scores
candidates, the lid band that keeps lid margins out, the confidence gate, and a video's last fit as a start."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest

from irisnav.realdata import Entry, is_found, load_annotations, read_image
from schemas import Box, Crop, Header, IrisFit, Regions
from services.common.geometry import Ellipse
from services.fit.config import FitConfig
from services.fit.core import (
    BoxPx,
    annulus_darkness,
    box_agreement,
    detection_agreement,
    ellipse_points,
    fit_iris,
    limbus_search,
    straight_edges,
    transposed,
)
from services.fit.node import FitNode

REAL = Path(__file__).parent / "data" / "real"
TRACK_THRESHOLD = 0.05  # the min_confidence calibrated on the training split (see FitConfig)

CFG = FitConfig()


def eye_image(cx: float = 160.0, cy: float = 120.0, r: float = 50.0, lids: bool = False,
              swab: bool = False) -> np.ndarray:
    """A textured iris with a pupil on a sclera, optional lids over its top and bottom and a white swab over its
    right side; drawn at 4x and reduced (anti-aliased edges)."""
    s = 4
    rng = np.random.default_rng(1)
    big = np.full((240 * s, 320 * s, 3), (205, 210, 215), np.uint8)
    cv2.circle(big, (round(cx * s), round(cy * s)), round(r * s), (95, 80, 60), -1, cv2.LINE_AA)
    for _ in range(60):  # radial iris fibres
        t = rng.uniform(0, 2 * math.pi)
        p0 = (round((cx + 0.45 * r * math.cos(t)) * s), round((cy + 0.45 * r * math.sin(t)) * s))
        p1 = (round((cx + 0.92 * r * math.cos(t)) * s), round((cy + 0.92 * r * math.sin(t)) * s))
        cv2.line(big, p0, p1, (int(rng.integers(50, 130)),) * 3, s)
    cv2.circle(big, (round(cx * s), round(cy * s)), round(0.4 * r * s), (15, 15, 15), -1, cv2.LINE_AA)
    if lids:
        skin = (120, 150, 190)
        cv2.rectangle(big, (0, 0), (320 * s, round((cy - 0.7 * r) * s)), skin, -1)
        cv2.line(big, (0, round((cy - 0.7 * r) * s)), (320 * s, round((cy - 0.7 * r) * s)), (30, 30, 30), 3 * s)
        cv2.rectangle(big, (0, round((cy + 0.8 * r) * s)), (320 * s, 240 * s), skin, -1)
    if swab:
        cv2.rectangle(big, (round((cx + 0.8 * r) * s), 0), (320 * s, 240 * s), (250, 250, 250), -1)
    img = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA)
    return np.asarray(img, np.uint8)


def truth(cx: float = 160.0, cy: float = 120.0, r: float = 50.0) -> Ellipse:
    # drawing at 4x and reducing puts pixel centres 3/8 px up-left of the big image's
    return Ellipse(cx - 0.375, cy - 0.375, r, r, 0.0)


def test_box_agreement_is_one_within_the_box_error_and_falls_for_a_smaller_fit() -> None:
    box = (100.0, 70.0, 200.0, 170.0)
    assert box_agreement(Ellipse(150, 120, 50, 50, 0), box, CFG) == pytest.approx(1.0)
    assert box_agreement(Ellipse(154, 120, 53, 47, 0), box, CFG) == pytest.approx(1.0)  # within tolerance
    small = box_agreement(Ellipse(140, 120, 38, 36, 0), box, CFG)  # a pupil or an instrument's edge
    assert small < 0.2
    lid = box_agreement(Ellipse(150, 120, 50, 50, 0), (100.0, 90.0, 200.0, 150.0), CFG)  # lids clip the box
    assert lid == pytest.approx(1.0)


def test_a_box_around_part_of_a_real_iris_gives_the_limbus_not_a_boundary_inside_it() -> None:
    """A detector's box around an eye it has not seen is often too small and off to one side (the real validation
    photos: median width 0.91 of the iris'); the fit in it takes a boundary inside the limbus, which fits that box
    better. The fit in the box grown by ``box_grow`` finds the larger boundary around it, with iris between."""
    def part_of_the_iris(e: Entry) -> list[BoxPx]:
        assert e.iris_box is not None
        b = e.iris_box
        w, h = b[2] - b[0], b[3] - b[1]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        # 0.8 of the iris box, 0.12 of its width to one side
        return [(cx + (dx - 0.4) * w, cy - 0.4 * h, cx + (dx + 0.4) * w, cy + 0.4 * h) for dx in (-0.12, 0.12)]

    counts = {grow: right_and_wrong(msgspec.structs.replace(CFG, box_grow=grow, box_extend=CFG.box_extend
                                                            if grow > 1.0 else 0.0), part_of_the_iris)[0]
              for grow in (1.0, CFG.box_grow)}
    assert counts[CFG.box_grow] >= 28, counts  # of 40 (23 without the grown box)
    assert counts[CFG.box_grow] >= counts[1.0] + 4, counts


def right_and_wrong(cfg: FitConfig, boxes: Callable[[Entry], list[BoxPx]]) -> tuple[int, int]:
    """Fits on the training photos in ``boxes(entry)`` with the annotated eye box as the sclera box: how many are
    right (the found rule against the annotated limbus) and how many found but wrong."""
    ann = load_annotations(REAL / "photos.json")
    right = wrong = 0
    for e in ann.entries:
        if e.split != "train" or e.limbus is None or e.iris_box is None or e.eye_box is None:
            continue
        img = read_image(ann.resolve(e.image))
        for box in boxes(e):
            f = fit_iris(img, (0, 0), box, e.eye_box, cfg)
            ok = f.found and f.ellipse is not None and is_found(f.ellipse, e.limbus)
            right += ok
            wrong += f.found and not ok
    return right, wrong


def test_a_box_around_the_pupil_of_a_real_eye_gives_the_limbus_around_it() -> None:
    """A dark-brown iris' pupil is the crisper dark blob, and the detector boxes it (the real validation photos of
    one person: all four). Boxes of 0.4 of the annotated iris about its centre, the annotated eye box as the sclera
    box: the fit in the box finds the pupil, or nothing; in the boxes grown by ``pupil_box_grow``, the limbus."""
    def pupil(e: Entry) -> list[BoxPx]:
        assert e.limbus is not None
        r = 0.4 * (e.limbus.a + e.limbus.b) / 2.0
        return [(e.limbus.cx - r, e.limbus.cy - r, e.limbus.cx + r, e.limbus.cy + r)]

    counts = {grow: right_and_wrong(msgspec.structs.replace(CFG, pupil_box_grow=grow), pupil)
              for grow in ((), CFG.pupil_box_grow)}
    assert counts[()][0] == 0, counts  # the pupil, or nothing: never the limbus
    assert counts[CFG.pupil_box_grow][0] >= 14, counts  # of 20 (16 now)
    assert counts[CFG.pupil_box_grow][1] <= counts[()][1], counts  # no more wrong ones (3 and 3)


def test_a_box_that_misses_one_side_of_a_real_iris_gives_the_limbus() -> None:
    """The detector's box beside a highlight or around the darker part of an unseen iris misses a side of it, which
    a box grown about its centre does not reach: the fit is also tried in the box widened to one side
    (``box_extend``). Boxes missing 0.3 of the annotated iris box's width, on one side, then the other."""
    def one_side_missed(e: Entry) -> list[BoxPx]:
        assert e.iris_box is not None
        x0, y0, x1, y1 = e.iris_box
        w, h = x1 - x0, y1 - y0
        top, bottom = y0 + 0.05 * h, y1 - 0.05 * h
        return [(x0 + 0.3 * w, top, x1, bottom), (x0, top, x1 - 0.3 * w, bottom)]

    counts = {extend: right_and_wrong(msgspec.structs.replace(CFG, box_extend=extend), one_side_missed)
              for extend in (0.0, CFG.box_extend)}
    assert counts[CFG.box_extend][0] >= 25, counts  # of 40 (27 now, 21 without the widened boxes)
    assert counts[CFG.box_extend][0] >= counts[0.0][0] + 4, counts
    assert counts[CFG.box_extend][1] <= counts[0.0][1], counts  # and fewer wrong ones (8 against 14)


def test_an_eye_opening_taller_than_wide_is_fitted_as_the_upright_eye_transposed() -> None:
    """A camera on its side (a temporal approach, an eye camera mounted turned): the lids are left and right of the
    iris. The fit runs on the crop transposed, without the eye prior (``turned_eye_prior``), so it gives exactly the
    upright eye's fit without the prior, transposed; without that the lid band, the lateral sectors and the box
    agreement expect lids where there are none. (Exactly up to RANSAC's draws: the rays run the other way round in
    a mirrored image.)"""
    img = eye_image(lids=True)
    box, eye = (108.0, 68.0, 212.0, 172.0), (40.0, 85.0, 280.0, 160.0)
    cfg = CFG
    assert cfg.upright_ratio == 1.15 and not cfg.turned_eye_prior  # the defaults
    upright = fit_iris(img, (0, 0), box, eye, msgspec.structs.replace(cfg, eye_prior=False))
    assert upright.found and upright.ellipse is not None and is_found(upright.ellipse, truth())
    side = fit_iris(np.ascontiguousarray(np.swapaxes(img, 0, 1)), (0, 0), (box[1], box[0], box[3], box[2]),
                    (eye[1], eye[0], eye[3], eye[2]), cfg)
    assert side.found and side.ellipse is not None
    assert side.confidence == pytest.approx(upright.confidence, rel=0.02)
    t = transposed(upright.ellipse)
    assert (side.ellipse.cx, side.ellipse.cy, side.ellipse.a, side.ellipse.b) == pytest.approx((t.cx, t.cy, t.a, t.b),
                                                                                               abs=0.1)
    assert side.sclera_center == pytest.approx(((eye[1] + eye[3]) / 2, (eye[0] + eye[2]) / 2))


def test_annulus_darkness_tells_iris_from_sclera_between_two_boundaries() -> None:
    mono = cv2.cvtColor(eye_image(), cv2.COLOR_BGR2GRAY)
    t = truth()
    inside = Ellipse(t.cx + 8, t.cy, 38.0, 38.0, 0.0)  # a boundary in the iris, touching the limbus on one side
    assert annulus_darkness(mono, inside, t) > 0.7  # iris between it and the limbus
    assert annulus_darkness(mono, t, Ellipse(t.cx, t.cy, 65.0, 65.0, 0.0)) < 0.1  # sclera between
    assert annulus_darkness(mono, t, t) == 0.0  # nothing between


def test_limbus_search_finds_the_limbus_from_an_offset_box() -> None:
    img = cv2.cvtColor(eye_image(), cv2.COLOR_BGR2GRAY).astype(np.float32)
    found = limbus_search(img, (118.0, 75.0, 218.0, 175.0), 50.0, (0, 0), CFG)  # box 8 px right, 5 down
    assert found is not None
    t = truth()
    assert math.hypot(found.cx - t.cx, found.cy - t.cy) < 4.0 and found.a == pytest.approx(50.0, abs=3.0)


def _oracle(name: str, seeds: range) -> list[tuple[bool, bool, float]]:
    """(found, right, confidence) of the fit with the annotated iris and eye boxes on the training split of a real
    annotation file (what the fit does when the detector is right), for each RANSAC seed."""
    ann = load_annotations(REAL / name)
    out = []
    for e in ann.entries:
        if e.split != "train" or e.limbus is None or e.iris_box is None:
            continue
        img = read_image(ann.resolve(e.image))
        for seed in seeds:
            res = fit_iris(img, (0, 0), e.iris_box, e.eye_box, msgspec.structs.replace(CFG, seed=seed))
            out.append((res.found, is_found(res.ellipse, e.limbus), res.confidence))
    return out


#: over 4 seeds (one seed's count moves by 1-3 with the random draws): measured photos 71 right / 6 wrong
#: confident of 80, surgery 142 / 2 of 144 (the fit before the 256-hypothesis RANSAC and the pupil checks: 73 / 6
#: and 131 / 11)
@pytest.mark.parametrize("name,least_right,most_wrong", [("photos.json", 68, 7), ("surgery.json", 136, 4)])
def test_real_limbi_with_the_annotated_boxes(name: str, least_right: int, most_wrong: int) -> None:
    """Lid margins, lashes, glasses glare, a swab over the limbus: with right boxes the fit finds most limbi, and
    what it gets wrong scores under the tracking threshold the stage ships with."""
    res = _oracle(name, range(4))
    right = sum(f and r for f, r, _ in res)
    wrong_confident = sum(f and not r and c >= TRACK_THRESHOLD for f, r, c in res)
    assert right >= least_right and wrong_confident <= most_wrong, (right, wrong_confident, len(res))


def test_low_confidence_fits_are_not_found_but_keep_their_ellipse() -> None:
    img = eye_image()
    box = (110.0, 70.0, 210.0, 170.0)
    res = fit_iris(img, (0, 0), box, None, CFG)
    assert res.found
    gated = fit_iris(img, (0, 0), box, None, msgspec.structs.replace(CFG, min_confidence=res.confidence + 0.01))
    assert not gated.found and gated.reason == "low_confidence" and gated.ellipse is not None


def test_detection_agreement_maps_the_box_score_range() -> None:
    assert detection_agreement(0.9, CFG) == 1.0 and detection_agreement(0.4, CFG) == pytest.approx(1.0)
    assert detection_agreement(0.275, CFG) == pytest.approx(0.5) and detection_agreement(0.1, CFG) == 0.0
    assert detection_agreement(0.2, msgspec.structs.replace(CFG, box_score_range=(0.3, 0.3))) == 1.0  # off
    with pytest.raises(ValueError, match="box_score_range"):
        msgspec.structs.replace(CFG, box_score_range=(0.5, 0.2)).validate()


def _regions(img: np.ndarray, box: tuple[float, float, float, float], seq: int, stamp_ns: int) -> Regions:
    return Regions(header=Header(seq=seq, stamp_ns=stamp_ns, frame_id="camera"), image_width=img.shape[1],
                   image_height=img.shape[0],
                   boxes=(Box(label="iris", class_id=0, score=0.9, x0=box[0], y0=box[1], x1=box[2], y1=box[3]),),
                   crop=Crop(x0=0, y0=0, width=img.shape[1], height=img.shape[0], encoding="bgr8",
                             data=np.ascontiguousarray(img).tobytes()))


def test_a_video_track_starts_from_the_last_fit_only_while_it_is_recent() -> None:
    node = FitNode(CFG)
    img = eye_image()
    box = (110.0, 70.0, 210.0, 170.0)
    (_, first), = node.handle("regions", _regions(img, box, 0, 0), 0)
    assert isinstance(first, IrisFit) and first.found
    assert node._previous(int(0.1e9)) is not None  # noqa: SLF001 (the node's own memory)
    assert node._previous(int(1e9)) is None  # noqa: SLF001 (too old: a new search)
    assert node._previous(-1) is None  # noqa: SLF001 (time went back: a new stream)
    (_, second), = node.handle("regions", _regions(img, box, 1, int(33e6)), 0)
    assert isinstance(second, IrisFit) and second.found and second.iris is not None and first.iris is not None
    assert abs(second.iris.cx - first.iris.cx) < 0.05


def test_edges_on_a_straight_run_are_told_from_the_limbus() -> None:
    """An instrument's edge across the limbus (a chord where the ellipse's arc should be) is straight; the
    limbus, a noisy one included, bends as the ellipse does; on a small iris the arc's sagitta is within the edges'
    noise and nothing is called straight."""
    rng = np.random.default_rng(3)
    e = Ellipse(300.0, 200.0, 100.0, 80.0, 20.0)
    t = np.arange(CFG.rays, dtype=np.float64) * (2.0 * math.pi / CFG.rays)
    arc = ellipse_points(e, t) + rng.normal(0.0, 0.3, (CFG.rays, 2))
    rays = np.arange(CFG.rays)
    assert not straight_edges(arc, rays, e, CFG).any()
    # rays 10-35: an instrument's straight edge, the chord between those rays' limbus points, 0.3 px noise
    chord = np.linspace(0.0, 1.0, 26)[:, None]
    p0, p1 = ellipse_points(e, t[[10, 35]])
    edges = arc.copy()
    edges[10:36] = p0 + chord * (p1 - p0) + rng.normal(0.0, 0.3, (26, 2))
    straight = straight_edges(edges, rays, e, CFG)
    assert straight[12:34].all() and not straight[:8].any() and not straight[38:].any()
    # some rays found no edge: the run still counts
    keep = np.ones(CFG.rays, dtype=bool)
    keep[[15, 20, 27]] = False
    assert straight_edges(edges[keep], rays[keep], e, CFG)[12:31].all()
    # a stray edge on the run (a glint on the blade, a crypt of the iris beside it) neither hides the run nor is
    # called straight itself (before the line was fitted again without it, the run around it went undetected: a
    # drape's edge across the real surgery view held the fit's top, which then crept under the knife frame by frame)
    stray = edges.copy()
    stray[[18, 29]] += 8.0 * np.array([math.cos(t[18]), math.sin(t[18])])
    flagged = straight_edges(stray, rays, e, CFG)
    assert flagged[12:18].all() and flagged[19:29].all() and flagged[30:34].all(), np.flatnonzero(flagged)
    assert not flagged[18] and not flagged[29]
    bent = arc.copy()  # nor does leaving strays out make a limbus arc straight
    bent[[18, 29]] = stray[[18, 29]]
    assert not straight_edges(bent, rays, e, CFG).any()
    # a 20 px iris: the arc's sagitta over such a run is about a pixel, the edges' noise: nothing is told
    small = Ellipse(50.0, 50.0, 20.0, 18.0, 0.0)
    pts = ellipse_points(small, t)
    q0, q1 = ellipse_points(small, t[[10, 35]])
    pts[10:36] = q0 + chord * (q1 - q0)
    assert not straight_edges(pts, rays, small, CFG).any()
