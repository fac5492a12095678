"""Procedural texture maps for the iris, the sclera and the backdrop (see :class:`Textures`)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from services.sim.appearance import IRIS_EXTENT, SCLERA_EXTENT, Look, Textures

F32 = NDArray[np.float32]

IRIS_POLAR_ROWS, IRIS_POLAR_COLS = 64, 512
IRIS_TEXELS = 256
SCLERA_TEXELS = 640
BACKDROP_TEXELS = 384
BACKDROP_MM_PER_TEXEL = 0.4


def smooth_noise(rng: np.random.Generator, rows: int, cols: int, cells: tuple[int, int], periodic: bool) -> F32:
    """Band-limited noise of unit standard deviation: a ``cells`` grid of normal values, cubic-interpolated.

    With ``periodic`` the columns wrap around (``cols`` must then be a multiple of ``cells[1]``).
    """
    g = rng.standard_normal(cells).astype(np.float32)
    if periodic:
        big = cv2.resize(np.hstack([g, g, g]), (3 * cols, rows), interpolation=cv2.INTER_CUBIC)
        out = np.ascontiguousarray(big[:, cols : 2 * cols], dtype=np.float32)
    else:
        out = np.asarray(cv2.resize(g, (cols, rows), interpolation=cv2.INTER_CUBIC), dtype=np.float32)
    sd = float(out.std())
    return out / sd if sd > 1e-6 else out


def smoothstep(e0: float, e1: float, x: F32) -> F32:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(np.float32)


def _square_grid(texels: int, extent: float) -> tuple[F32, F32]:
    c = np.linspace(-extent, extent, texels, dtype=np.float32)
    return c[None, :].repeat(texels, 0), c[:, None].repeat(texels, 1)


def iris_polar(look: Look, rng: np.random.Generator) -> F32:
    """The iris in polar form: rows the radius 0..IRIS_EXTENT (iris radii), columns the angle 0..2pi."""
    rows, cols = IRIS_POLAR_ROWS, IRIS_POLAR_COLS
    rho = np.linspace(0.0, IRIS_EXTENT, rows, dtype=np.float32)[:, None]
    fibres = 0.7 * smooth_noise(rng, rows, cols, (4, 128), True) + 0.3 * smooth_noise(rng, rows, cols, (16, 256), True)
    lum = 1.0 + look.iris_contrast * fibres
    wobble = 0.04 * smooth_noise(rng, rows, cols, (2, 16), True)
    lum *= 1.0 + look.collarette * np.exp(-(((rho - 0.55 - wobble) / 0.06) ** 2))
    lum *= 1.0 - look.limbal_ring * smoothstep(0.8, 1.0, rho)
    crypts = np.zeros((rows, cols), np.uint8)
    for _ in range(look.crypts):
        c = (int(rng.integers(0, cols)), int(rng.uniform(0.5, 0.85) / IRIS_EXTENT * rows))
        axes = (int(rng.integers(3, 10)), int(rng.integers(1, 4)))
        cv2.ellipse(crypts, c, axes, 90.0, 0.0, 360.0, 255, -1, cv2.LINE_AA)
    crypt_mask = cv2.GaussianBlur(crypts.astype(np.float32) / 255.0, (0, 0), 1.0)
    lum *= 1.0 - 0.45 * crypt_mask
    base = np.asarray(look.iris_color, dtype=np.float32)
    inner = base * np.float32(rng.uniform(0.9, 1.35))  # pigment near the pupil differs a little
    mix = smoothstep(0.4, 0.65, rho)[..., None]
    return ((inner * (1.0 - mix) + base * mix) * lum[..., None]).astype(np.float32)


def iris_texture(look: Look, rng: np.random.Generator, detail: float = 1.0) -> F32:
    """Square iris map (see :class:`Textures`): radial fibres, collarette, crypts and a limbal ring."""
    polar = iris_polar(look, rng)
    n = max(32, round(IRIS_TEXELS * detail))
    x, y = _square_grid(n, IRIS_EXTENT)
    mx = ((np.arctan2(y, x) * (IRIS_POLAR_COLS / (2.0 * math.pi))) % IRIS_POLAR_COLS).astype(np.float32)
    my = (np.sqrt(x * x + y * y) * ((IRIS_POLAR_ROWS - 1) / IRIS_EXTENT)).astype(np.float32)
    tex = cv2.remap(polar, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(tex, 2.0, 255.0).astype(np.float32)


def sclera_texture(look: Look, rng: np.random.Generator, detail: float = 1.0) -> F32:
    """Square stereographic sclera map (see :class:`Textures`) with a tint and red veins.

    The stereographic radius is ``tan(theta / 2)`` for the angle ``theta`` from the gaze pole.
    """
    n = max(64, round(SCLERA_TEXELS * detail))
    x, y = _square_grid(n, SCLERA_EXTENT)
    rs = np.sqrt(x * x + y * y)
    lum = 1.0 + 0.04 * smooth_noise(rng, n, n, (12, 12), False)
    yellow = smoothstep(0.577, 1.732, rs)  # theta 60 -> 120 degrees
    veins = np.zeros((n, n), np.uint8)
    scale = (n - 1) / (2.0 * SCLERA_EXTENT)
    for k in range(look.veins):
        start, end = rng.uniform(85.0, 125.0), rng.uniform(34.0, 60.0)
        th = start - np.concatenate([[0.0], np.cumsum(rng.uniform(1.5, 3.5, 64))])
        om = rng.uniform(0.0, 2.0 * math.pi) + np.concatenate([[0.0], np.cumsum(rng.normal(0.0, 0.035, 64))])
        keep = th > end
        if keep.sum() >= 2:
            r = np.tan(np.radians(th[keep]) / 2.0)
            pts = np.stack([r * np.cos(om[keep]), r * np.sin(om[keep])], axis=1) + SCLERA_EXTENT
            arr = np.round(pts * scale * 16).astype(np.int32).reshape(-1, 1, 2)
            thick = 2 if k % 4 == 0 else 1
            cv2.polylines(veins, [arr], False, 255, max(1, round(thick * detail)), cv2.LINE_AA, shift=4)
    vein_alpha = cv2.GaussianBlur(veins, (0, 0), 0.8).astype(np.float32)
    vein_alpha *= np.float32(look.vein_strength / 255.0) * smoothstep(0.268, 0.521, rs)  # theta 30 -> 55 degrees
    base = np.asarray(look.sclera_color, dtype=np.float32)
    vein_color = np.asarray(look.vein_color, np.float32)
    if look.vessel_branches > 0:
        vessels = vessel_tree_alpha(look, rng, n) * smoothstep(0.25, 0.3, rs)  # up to the limbus (theta ~ 29 deg)
        vein_alpha = np.maximum(vein_alpha, vessels)
    if look.sclera_blotch > 0:
        blotch = smoothstep(0.2, 1.6, smooth_noise(rng, n, n, (7, 7), False) + 0.6 * smooth_noise(rng, n, n, (25, 25),
                                                                                                     False))
        vein_alpha = np.maximum(vein_alpha, np.float32(look.sclera_blotch) * blotch)
    keep = lum * (1.0 - vein_alpha)
    color = np.empty((n, n, 3), np.float32)
    for ch, tint in enumerate((-18.0, -6.0, 0.0)):
        color[..., ch] = keep * (base[ch] + np.float32(tint) * yellow) + vein_alpha * vein_color[ch]
    return np.clip(color, 2.0, 255.0, out=color)


def vessel_tree_alpha(look: Look, rng: np.random.Generator, n: int) -> F32:
    """Opacity (0..1) of ``look.vessel_branches`` branching vessel trees on the ``n`` x ``n`` stereographic sclera map:
    each a thicker trunk from far back towards the limbus, splitting twice into thinner, wiggly twigs. Every
    level of branches is grown at once (random walks in degrees on the eyeball, stopping at the limbus)."""
    canvas = np.zeros((n, n), np.uint8)
    scale = (n - 1) / (2.0 * SCLERA_EXTENT)
    m = look.vessel_branches
    th0, om0 = rng.uniform(38.0, 95.0, m), rng.uniform(0.0, 2.0 * math.pi, m)
    h0, steps = rng.normal(0.0, 0.4, m), rng.integers(15, 45, m)
    for depth in range(3):
        m = th0.size
        if m == 0:
            break
        S = int(steps.max())
        heading = h0[:, None] + np.cumsum(rng.normal(0.0, 0.35, (m, S)), axis=1)
        step = rng.uniform(0.8, 2.0, (m, S))  # degrees on the eyeball
        th = th0[:, None] - np.concatenate([np.zeros((m, 1)), np.cumsum(step * np.cos(heading), axis=1)[:, :-1]],
                                           axis=1)
        turn = np.radians(step * np.sin(heading)) / np.maximum(np.sin(np.radians(th)), 0.2)
        om = om0[:, None] + np.concatenate([np.zeros((m, 1)), np.cumsum(turn, axis=1)[:, :-1]], axis=1)
        valid = np.cumprod(th >= 30.0, axis=1).astype(bool) & (np.arange(S)[None, :] < steps[:, None])
        r = np.tan(np.radians(th) / 2.0)
        pts = np.round((np.stack([r * np.cos(om), r * np.sin(om)], axis=2) + SCLERA_EXTENT) * scale * 16)
        pts = pts.astype(np.int32)
        counts = valid.sum(axis=1)
        polys = [pts[i, : counts[i]].reshape(-1, 1, 2) for i in range(m) if counts[i] >= 2]
        if polys:
            cv2.polylines(canvas, polys, False, (255, 200, 150)[depth], max(1, round(n / 500)) if depth == 0 else 1,
                          cv2.LINE_AA, shift=4)
        fork = valid & (rng.random((m, S)) < 0.12)
        bi, bk = np.nonzero(fork)
        side = np.where(rng.random(bi.size) < 0.5, 1.0, -1.0)
        th0, om0 = th[bi, bk], om[bi, bk]
        h0 = heading[bi, bk] + side * rng.uniform(0.5, 1.3, bi.size)
        steps = rng.integers(4, 14, bi.size)
    alpha = cv2.GaussianBlur(canvas, (0, 0), 0.7).astype(np.float32) / np.float32(255.0)
    return np.asarray(alpha * np.float32(look.vessel_strength), dtype=np.float32)


def surgical_drape_texture(base: NDArray[np.float32], rng: np.random.Generator, n_full: int) -> F32:
    """Plastic/paper drape sheets seen through a microscope: two or three sheets of slightly different tints
    (overlapping with bright edges), long soft folds with a highlight and a shadow each, and a little sheen.
    (Drawn at half resolution and enlarged: the drape is out of focus anyway.)"""
    n = max(32, n_full // 2)
    yy, xx = (np.mgrid[0:n, 0:n].astype(np.float32) / np.float32(n - 1))
    img = np.empty((n, n, 3), np.float32)
    img[:] = base
    warp = 0.04 * smooth_noise(rng, n, n, (4, 4), False)
    edges = np.zeros((n, n), np.float32)
    for _ in range(int(rng.integers(1, 4))):
        a = rng.uniform(0.0, 2.0 * math.pi)
        s = (xx - 0.5) * math.cos(a) + (yy - 0.5) * math.sin(a) - rng.uniform(-0.35, 0.35) + warp
        m = smoothstep(-0.004, 0.004, s)
        tint = (base * rng.uniform(0.75, 1.2, 3) + rng.uniform(-20.0, 20.0)).astype(np.float32)
        img += m[..., None] * (tint - img)
        edges = np.maximum(edges, np.exp(-(s / 0.006) ** 2))
    lum = 1.0 + 0.1 * smooth_noise(rng, n, n, (5, 5), False) + 0.025 * smooth_noise(rng, n, n, (60, 60), False)
    for _ in range(int(rng.integers(4, 11))):
        a = rng.uniform(0.0, math.pi)
        s = (xx - 0.5) * math.cos(a) + (yy - 0.5) * math.sin(a) - rng.uniform(-0.6, 0.6) + 2.0 * warp
        w = rng.uniform(0.006, 0.04)
        ridge, shade = rng.uniform(0.1, 0.45), rng.uniform(0.1, 0.35)
        lum += ridge * np.exp(-(s / w) ** 2) - shade * np.exp(-((s - 1.8 * w) / w) ** 2)
    lum += 0.5 * edges
    out = cv2.resize(np.clip(img * lum[..., None], 2.0, 255.0), (n_full, n_full), interpolation=cv2.INTER_LINEAR)
    return np.asarray(out, dtype=np.float32)


def backdrop_texture(look: Look, rng: np.random.Generator, detail: float = 1.0) -> F32:
    """The plane behind the eye: a surgical drape, skin, a plain surface or random clutter."""
    n = max(64, round(BACKDROP_TEXELS * detail))
    base = np.asarray(look.backdrop_color, dtype=np.float32)
    low = smooth_noise(rng, n, n, (5, 5), False)
    mid = smooth_noise(rng, n, n, (40, 40), False)
    fine = smooth_noise(rng, n, n, (160, 160), False)
    if look.backdrop == "drape":
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        weave = np.sin(2.0 * math.pi * xx / 3.0) * np.sin(2.0 * math.pi * yy / 3.0)
        lum = 1.0 + 0.12 * low + 0.04 * mid + 0.04 * weave + 0.03 * fine
    elif look.backdrop == "skin":
        wrinkles = np.zeros((n, n), np.uint8)
        for _ in range(int(rng.integers(2, 7))):
            x0, y0 = rng.uniform(0, n, 2)
            ang = rng.uniform(0.0, math.pi)
            t = np.linspace(-1.0, 1.0, 12)[:, None]
            length = rng.uniform(0.2, 0.6) * n
            bend = rng.uniform(-0.15, 0.15) * n
            pts = np.hstack([x0 + t * length * math.cos(ang) - bend * (t**2) * math.sin(ang),
                             y0 + t * length * math.sin(ang) + bend * (t**2) * math.cos(ang)])
            cv2.polylines(wrinkles, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], False, 255, 2,
                          cv2.LINE_AA, shift=4)
        wr = cv2.GaussianBlur(wrinkles.astype(np.float32) / 255.0, (0, 0), 2.0)
        lum = (1.0 + 0.08 * low + 0.05 * mid + 0.03 * fine) * (1.0 - 0.18 * wr)
    elif look.backdrop == "plain":
        lum = 1.0 + 0.05 * low + 0.02 * fine
    elif look.backdrop == "surgical":
        return surgical_drape_texture(base, rng, n)
    else:
        return clutter_texture(base, rng, n)
    return np.clip(base * lum[..., None], 2.0, 255.0).astype(np.float32)


def clutter_texture(base: NDArray[np.float32], rng: np.random.Generator, n: int) -> F32:
    """Random bright shapes on a base colour: a backdrop for domain randomization."""
    img = np.empty((n, n, 3), np.float32)
    img[:] = base
    for _ in range(int(rng.integers(5, 25))):
        col = tuple(float(c) for c in rng.uniform(40.0, 250.0, 3))
        p = tuple(int(v) for v in rng.integers(0, n, 2))
        kind = int(rng.integers(0, 3))
        if kind == 0:
            q = tuple(int(v) for v in rng.integers(0, n, 2))
            cv2.rectangle(img, p, q, col, -1)
        elif kind == 1:
            cv2.circle(img, p, int(rng.integers(4, n // 6)), col, -1, cv2.LINE_AA)
        else:
            q = tuple(int(v) for v in rng.integers(0, n, 2))
            cv2.line(img, p, q, col, int(rng.integers(1, 8)), cv2.LINE_AA)
    img = np.asarray(cv2.GaussianBlur(img, (0, 0), 1.0), dtype=np.float32)
    img *= (1.0 + 0.1 * smooth_noise(rng, n, n, (6, 6), False))[..., None]
    return np.clip(img, 2.0, 255.0).astype(np.float32)


def make_textures(look: Look, rng: np.random.Generator, detail: float = 1.0) -> Textures:
    """All texture maps of one eye and its surroundings, from ``look`` and ``rng`` (deterministic).

    ``detail`` scales the maps' resolution (1 suits an iris of about 170 px across; less is faster).
    """
    n_backdrop = max(64, round(BACKDROP_TEXELS * detail))
    return Textures(
        iris=iris_texture(look, rng, detail),
        sclera=sclera_texture(look, rng, detail),
        backdrop=backdrop_texture(look, rng, detail),
        backdrop_mm_per_texel=BACKDROP_MM_PER_TEXEL * BACKDROP_TEXELS / n_backdrop,
    )
