"""Ray-cast a model eye seen by a pinhole camera, with exact analytic ground truth.

What is rendered (camera frame, mm; pixels with centres at integer coordinates, OpenCV convention):

- the eyeball, a sphere, textured as sclera (with veins) and lit by distant lights (Lambert plus a wet
  specular lobe, which on the cornea gives the corneal highlight);
- the iris, a flat textured disc in the limbus plane, and the pupil, a dark concentric disc in it;
- the cornea is clear and does not refract: the visible limbus is exactly the projection of the 3D limbus
  circle, so the truth ellipse is exact. Rays through the corneal cap that miss the iris disc (seen only at
  grazing angles) are shaded like sclera, so the eyeball's silhouette is that of the whole sphere;
- optional eyelids (an opening fixed in the head frame) covering part of the eyeball, a backdrop plane (drape,
  skin, ...) behind it, soft shadow bands, dark distractor discs and bars, vignetting, blur, noise, JPEG.

Rays are cast, one per pixel centre, only inside the bounding box of the eyeball's projection (plus a
margin); the backdrop is a texture warped onto the image. Edges are anti-aliased analytically: for every edge
(eyeball silhouette, limbus, pupil, eyelid margins, distractors) a smooth implicit function ``f`` of the pixel
is divided by its image gradient to give a signed distance ``s`` in pixels, and the pixel's coverage is
``clip(0.5 - s, 0, 1)`` -- a unit box filter across the edge, symmetric, so a coverage of 0.5 lies exactly on
the edge and the rendering has no sub-pixel bias. The limbus coverage comes from the ray-plane intersection
(radius in the iris plane), independently of the conic used for the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np
from numpy.typing import NDArray

from services.common.geometry import Ellipse, Intrinsics, conic_to_ellipse, half_extents, project_circle_conic
from services.sim.appearance import IRIS_EXTENT, SCLERA_EXTENT, Appearance, Bar, Disc, Lids
from services.sim.errors import SynthError
from services.sim.model import EyeInCamera, EyeState, eye_in_camera
from services.sim.truth import Box, Truth

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]

BACKDROP_MAX_SIDE = 512  # the backdrop is warped at a resolution with at most this many pixels a side
EDGE_MARGIN_PX = 2
LID_BULGE = 0.12


@dataclass(frozen=True, eq=False)
class EyeLayers:
    """What :func:`shade_eye` computed inside the eye box (rows y0:y1, columns x0:x1 of the image)."""

    x0: int
    y0: int
    color: F32  # (h, w, 3) eye colour, lit
    eye_alpha: F32  # (h, w) coverage of the visible eye region (silhouette inside the lid opening)
    iris_alpha: F32  # (h, w) coverage of the visible iris
    backdrop_factor: F32  # (h, w) factor on the backdrop: the lids' lash line and bulge (1 without lids)


def render(
    camera: Intrinsics,
    T_cam_world: F64,
    eye: EyeState,
    appearance: Appearance,
    rng: np.random.Generator,
    *,
    frame: int = 0,
) -> tuple[U8, Truth]:
    """Render one frame: a BGR uint8 image of ``camera``'s size and its :class:`Truth` (camera frame).

    ``T_cam_world`` is the camera pose (``X_cam = R X_world + t``), ``eye`` the eye in the world frame. ``rng``
    drives only the sensor noise, so a frame is a deterministic function of its arguments and the rng's state.
    """
    check_camera(camera)
    ec = eye_in_camera(eye, T_cam_world)
    img = backdrop_layer(camera, ec, appearance)
    sil = silhouette_ellipse(camera, ec)
    if appearance.contact_shadow > 0 and appearance.lids is None:
        apply_contact_shadow(img, camera, ec, appearance, sil)
    box = _bbox(camera, sil, EDGE_MARGIN_PX)
    layers = None
    if box is not None:
        layers = shade_eye(camera, ec, appearance, box)
        composite_eye(img, layers)
    for disc in appearance.discs:
        draw_distractor(img, camera, appearance, disc)
    for bar in appearance.bars:
        draw_distractor(img, camera, appearance, bar)
    out = finish(img, appearance, rng)
    return out, make_truth(camera, ec, layers, frame)


def check_camera(camera: Intrinsics) -> None:
    if camera.width <= 0 or camera.height <= 0:
        raise SynthError(f"camera width/height must be > 0, got {camera.width}x{camera.height}")
    if not (camera.fx > 0 and camera.fy > 0 and math.isfinite(camera.cx) and math.isfinite(camera.cy)):
        raise SynthError(f"camera fx, fy must be > 0 and cx, cy finite, got {camera}")
    if any(abs(k) > 0 for k in camera.dist):
        raise SynthError("camera.dist must be zero: the renderer draws an undistorted pinhole image")


# ---------------------------------------------------------------------------------------------- illumination


def illumination(camera: Intrinsics, app: Appearance, xs: F64, ys: F64) -> F32:
    """Exposure x vignetting x shadow bands at pixel coordinates ``xs`` (columns) and ``ys`` (rows)."""
    x = xs.astype(np.float32)[None, :]
    y = ys.astype(np.float32)[:, None]
    w2, h2 = (camera.width - 1) / 2.0, (camera.height - 1) / 2.0
    r2 = ((x - w2) ** 2 + (y - h2) ** 2) / np.float32(w2 * w2 + h2 * h2 + 1e-9)
    if app.vignetting_exponent != 1.0:
        r2 = r2 ** np.float32(app.vignetting_exponent)
    L = np.float32(app.level) * (1.0 - np.float32(app.vignetting) * r2)
    for band in app.shadows:
        a = math.radians(band.angle_deg)
        s = np.abs((x - w2) * np.float32(math.cos(a)) + (y - h2) * np.float32(math.sin(a)) - band.offset_px)
        t = np.clip((s - band.width_px / 2.0) / band.softness_px, 0.0, 1.0)
        L = L * (1.0 - np.float32(band.depth) * (1.0 - t * t * (3.0 - 2.0 * t)))
    return np.ascontiguousarray(L, dtype=np.float32)


def _gain(app: Appearance) -> F32:
    return np.asarray(app.color_gain, dtype=np.float32)


def _light_dirs(app: Appearance) -> list[tuple[F64, float, float, float]]:
    out = []
    for light in app.lights:
        d = np.asarray(light.direction, dtype=np.float64)
        out.append((d / np.linalg.norm(d), light.intensity, light.specular, light.spec_width))
    return out


def _ring_lobe(rv: F32, amplitude: float, width: float, ring_deg: float) -> F32:
    """A ring light's reflection: a lobe around the cone at ``ring_deg`` from the light's direction (``rv`` is the
    cosine between the mirrored view ray and that direction)."""
    theta = np.arccos(np.clip(rv, -1.0, 1.0))
    z = (theta - np.float32(math.radians(ring_deg))) * np.float32(1.0 / width)
    return np.asarray(np.float32(amplitude) * np.exp(np.float32(-0.5) * z * z), dtype=np.float32)


# ---------------------------------------------------------------------------------------------------- backdrop


def backdrop_layer(camera: Intrinsics, ec: EyeInCamera, app: Appearance) -> F32:
    """The lit backdrop plane (behind the eyeball, fixed to the head) over the whole image, float32 BGR."""
    W, H = camera.width, camera.height
    f = max(1, math.ceil(max(W, H) / BACKDROP_MAX_SIDE))
    Wl, Hl = math.ceil(W / f), math.ceil(H / f)
    tex = app.textures.backdrop
    hx, hy, hz = ec.head_rotation[:, 0], ec.head_rotation[:, 1], ec.head_rotation[:, 2]
    origin = ec.eyeball_center + app.backdrop_depth_mm * hz
    m = app.textures.backdrop_mm_per_texel
    sc = (tex.shape[1] - 1) / 2.0, (tex.shape[0] - 1) / 2.0
    H_full = camera.K @ np.column_stack([m * hx, m * hy, origin - m * (sc[0] * hx + sc[1] * hy)])
    low_to_full = np.array([[f, 0.0, (f - 1) / 2.0], [0.0, f, (f - 1) / 2.0], [0.0, 0.0, 1.0]])
    corners = np.array([[0.0, 0.0, 1.0], [W - 1.0, 0.0, 1.0], [0.0, H - 1.0, 1.0], [W - 1.0, H - 1.0, 1.0]])
    rays = (np.linalg.inv(camera.K) @ corners.T).T
    if float(np.dot(origin, hz)) > 0 and np.all(rays @ hz > 1e-6):
        low = cv2.warpPerspective(tex, np.linalg.inv(low_to_full) @ H_full, (Wl, Hl), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
    else:  # the plane is edge-on or behind: show its mean colour
        low = np.empty((Hl, Wl, 3), np.float32)
        low[:] = tex.reshape(-1, 3).mean(axis=0)
    diffuse = app.ambient + sum(i * max(float(np.dot(-hz, d)), 0.0) for d, i, _, _ in _light_dirs(app))
    xs = np.arange(Wl, dtype=np.float64) * f + (f - 1) / 2.0
    ys = np.arange(Hl, dtype=np.float64) * f + (f - 1) / 2.0
    L = illumination(camera, app, xs, ys) * np.float32(diffuse)
    low = low * L[..., None] * _gain(app)
    if f == 1:
        return np.ascontiguousarray(low[:H, :W])
    up = cv2.resize(low, (Wl * f, Hl * f), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(up[:H, :W])


# ---------------------------------------------------------------------------------------------------- the eye


def silhouette_ellipse(camera: Intrinsics, ec: EyeInCamera) -> Ellipse:
    """The image outline of the eyeball sphere (the cone of tangent rays cut by the image plane)."""
    E = ec.eyeball_center
    M = np.outer(E, E) - (float(E @ E) - ec.eyeball_radius**2) * np.eye(3)
    Ki = np.linalg.inv(camera.K)
    return conic_to_ellipse(Ki.T @ M @ Ki)


PixelBox = tuple[int, int, int, int]  # x0, y0, x1, y1: integer pixel indices, end-exclusive


def _bbox(camera: Intrinsics, e: Ellipse, margin: float) -> PixelBox | None:
    hx, hy = (v + margin for v in half_extents(e))
    x0, y0 = max(0, math.floor(e.cx - hx)), max(0, math.floor(e.cy - hy))
    x1, y1 = min(camera.width, math.ceil(e.cx + hx) + 1), min(camera.height, math.ceil(e.cy + hy) + 1)
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def contact_shadow_width(silhouette: Ellipse) -> float:
    return 0.12 * silhouette.b


def coverage(sd: F64) -> F32:
    """Box-filter coverage of a pixel whose centre is at signed distance ``sd`` (px, negative inside)."""
    return np.clip(0.5 - sd, 0.0, 1.0).astype(np.float32)


def grad_norm(f: F64) -> F64:
    """Image-gradient magnitude (central differences) of ``f`` on a grid padded by one pixel; crops the pad."""
    gx = (f[1:-1, 2:] - f[1:-1, :-2]) * 0.5
    gy = (f[2:, 1:-1] - f[:-2, 1:-1]) * 0.5
    return np.maximum(np.sqrt(gx * gx + gy * gy), 1e-12)


def _crop(a: F64) -> F64:
    return a[1:-1, 1:-1]


def ray_grid(camera: Intrinsics, box: PixelBox, pad: int) -> tuple[F64, F64]:
    """Ray directions ``(x/z, y/z)`` through the pixel centres of ``box`` grown by ``pad``: a row and a column."""
    x0, y0, x1, y1 = box
    dx = (np.arange(x0 - pad, x1 + pad, dtype=np.float64) - camera.cx) / camera.fx
    dy = (np.arange(y0 - pad, y1 + pad, dtype=np.float64) - camera.cy) / camera.fy
    return dx[None, :], dy[:, None]


def sphere_rays(camera: Intrinsics, ec: EyeInCamera, dx: F64, dy: F64) -> tuple[F64, F64, F64, F64]:
    """For rays ``t (dx, dy, 1)`` against the eyeball: ``b = d.E``, ``a = |d|^2``, the discriminant
    ``b^2 - a (|E|^2 - R^2)`` (> 0: hit) and its signed distance to the silhouette in pixels (< 0 inside)."""
    E, R = ec.eyeball_center, ec.eyeball_radius
    b = dx * E[0] + dy * E[1] + E[2]
    a = dx * dx + dy * dy + 1.0
    c = float(E @ E) - R * R
    disc = b * b - a * c
    gx = (2.0 * b * E[0] - 2.0 * dx * c) / camera.fx
    gy = (2.0 * b * E[1] - 2.0 * dy * c) / camera.fy
    return b, a, disc, -disc / np.maximum(np.sqrt(gx * gx + gy * gy), 1e-12)


def apply_contact_shadow(img: F32, camera: Intrinsics, ec: EyeInCamera, app: Appearance, sil: Ellipse) -> None:
    """Darken the backdrop next to the eyeball (a model eye lying on a drape), in place."""
    w = contact_shadow_width(sil)
    box = _bbox(camera, sil, 3.0 * w)
    if box is None:
        return
    dx, dy = ray_grid(camera, box, 0)
    sd = sphere_rays(camera, ec, dx, dy)[3]
    factor = 1.0 - app.contact_shadow * np.exp(-np.maximum(sd, 0.0) / w)
    x0, y0, x1, y1 = box
    img[y0:y1, x0:x1] *= factor.astype(np.float32)[..., None]


def _sample(tex: F32, u: F64, v: F64, extent: float) -> F32:
    """Bilinear lookup in a square map spanning ``[-extent, extent]`` in both coordinates (edges clamp)."""
    s = (tex.shape[0] - 1) / (2.0 * extent)
    out = cv2.remap(tex, ((u + extent) * s).astype(np.float32), ((v + extent) * s).astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32)


def iris_layer(camera: Intrinsics, ec: EyeInCamera, app: Appearance, eye: PixelBox) -> tuple[PixelBox, F32, F32] | None:
    """Ray-cast the iris plane inside the iris's bounding box (within ``eye``): the box, the iris coverage and the
    unlit iris/pupil colour there; None if the iris faces away or is out of the box.

    The coverage comes from the radius in the iris plane of each pixel's ray, ``(rho - r) / |grad rho|``."""
    if not ec.iris_faces_camera:
        return None
    e = conic_to_ellipse(project_circle_conic(camera.K, ec.iris_center, ec.normal, ec.iris_radius))
    box = _bbox(camera, e, EDGE_MARGIN_PX)
    if box is None:
        return None
    box = (max(box[0], eye[0]), max(box[1], eye[1]), min(box[2], eye[2]), min(box[3], eye[3]))
    if box[0] >= box[2] or box[1] >= box[3]:
        return None
    dx, dy = ray_grid(camera, box, 1)
    E, n, C = ec.eyeball_center, ec.normal, ec.iris_center
    ex, ey = ec.eye_rotation[:, 0], ec.eye_rotation[:, 1]
    denom = dx * n[0] + dy * n[1] + n[2]
    t_plane = np.where(denom < -1e-9, (float(E @ n) + ec.limbus_depth) / np.minimum(denom, -1e-9), 1e9)
    px = t_plane * (dx * ex[0] + dy * ex[1] + ex[2]) - float(C @ ex)
    py = t_plane * (dx * ey[0] + dy * ey[1] + ey[2]) - float(C @ ey)
    rho_p = np.sqrt(px * px + py * py)
    g_rho = grad_norm(rho_p)
    rho = _crop(rho_p)
    alpha = coverage((rho - ec.iris_radius) / g_rho)
    pupil_alpha = coverage((rho - ec.pupil_radius) / g_rho)
    r = ec.iris_radius
    col = _sample(app.textures.iris, _crop(px) / r, _crop(py) / r, IRIS_EXTENT)
    ruff = np.float32(1.0) - np.float32(0.5) * np.exp(-np.maximum(rho - ec.pupil_radius, 0.0) / (0.04 * r)).astype(
        np.float32)
    col *= ruff[..., None]
    col += pupil_alpha[..., None] * (np.asarray(app.pupil_color, np.float32) - col)
    return box, alpha, col


def shade_eye(camera: Intrinsics, ec: EyeInCamera, app: Appearance, box: PixelBox) -> EyeLayers:
    """Ray-cast the eye in ``box``: its lit colour and the coverages of the visible eye region and iris."""
    x0, y0, x1, y1 = box
    dx, dy = ray_grid(camera, box, 1)  # padded by one pixel for central differences (lids)
    b, a, disc, sd_ball = sphere_rays(camera, ec, dx, dy)
    ball_alpha = coverage(_crop(sd_ball))
    E = ec.eyeball_center
    t_hit = (b - np.sqrt(np.maximum(disc, 0.0))) / a  # misses: closest approach, projected on the sphere
    Np = [t_hit * dx - E[0], t_hit * dy - E[1], t_hit - E[2]]
    inv = 1.0 / np.sqrt(Np[0] ** 2 + Np[1] ** 2 + Np[2] ** 2)
    Np = [p * inv for p in Np]
    N = [_crop(p).astype(np.float32) for p in Np]
    shape = N[0].shape

    # sclera: stereographic coordinates of the normal in the eye frame
    R3 = ec.eye_rotation.astype(np.float32)
    ne = [N[0] * R3[0, j] + N[1] * R3[1, j] + N[2] * R3[2, j] for j in range(3)]
    den = np.maximum(1.0 - ne[2], np.float32(1e-6))
    color = _sample(app.textures.sclera, ne[0] / den, ne[1] / den, SCLERA_EXTENT)

    # lights: Lambert on the sphere and (softened) on the iris, a specular lobe on the wet surface
    vx = ((np.arange(x0, x1, dtype=np.float32) - np.float32(camera.cx)) / np.float32(camera.fx))[None, :]
    vy = ((np.arange(y0, y1, dtype=np.float32) - np.float32(camera.cy)) / np.float32(camera.fy))[:, None]
    vz = -1.0 / np.sqrt(vx * vx + vy * vy + 1.0)  # view = -ray / |ray|, towards the camera
    view = [vx * vz, vy * vz, vz]
    ndv = N[0] * view[0] + N[1] * view[1] + N[2] * view[2]
    diffuse = np.full(shape, app.ambient, np.float32)
    spec = np.zeros(shape, np.float32)
    n = ec.normal
    iris_diffuse = app.ambient
    for light, (d, inten, s_amp, s_w) in zip(app.lights, _light_dirs(app), strict=True):
        ndl = N[0] * np.float32(d[0]) + N[1] * np.float32(d[1]) + N[2] * np.float32(d[2])
        diffuse += np.float32(inten) * np.maximum(ndl, 0.0)
        iris_diffuse += inten * (0.5 + 0.5 * max(float(n @ d), 0.0))
        if s_amp > 0:
            rv = 2.0 * ndl * ndv - (view[0] * np.float32(d[0]) + view[1] * np.float32(d[1]) + vz * np.float32(d[2]))
            if light.ring_deg > 0:
                spec += _ring_lobe(rv, s_amp, s_w, light.ring_deg)
            else:
                spec += np.float32(s_amp) * np.exp((rv - 1.0) * np.float32(1.0 / (s_w * s_w)))
    color *= diffuse[..., None]

    iris_alpha = np.zeros(shape, np.float32)
    iris = iris_layer(camera, ec, app, box)
    if iris is not None:
        (ix0, iy0, ix1, iy1), alpha, icol = iris
        sub = (slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0))
        iris_alpha[sub] = alpha
        region = color[sub]
        region += alpha[..., None] * (icol * np.float32(iris_diffuse) - region)
    color += spec[..., None]

    backdrop_factor = np.ones(shape, np.float32)
    lid_alpha = np.zeros(shape, np.float32)
    if app.lids is not None:
        lid_alpha, eye_shade, lash = lid_layers(app.lids, ec, Np, silhouette_ellipse(camera, ec).b)
        color *= eye_shade[..., None]
        bulge = 1.0 + LID_BULGE * np.clip(ndv, 0.0, 1.0) ** 2  # the lids' skin is lit like the ball under it
        backdrop_factor = bulge * (1.0 - lash * ball_alpha)
    L = illumination(camera, app, np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    color *= L[..., None] * _gain(app)
    open_ = 1.0 - lid_alpha
    return EyeLayers(x0=x0, y0=y0, color=color, eye_alpha=ball_alpha * open_, iris_alpha=iris_alpha * open_,
                     backdrop_factor=backdrop_factor.astype(np.float32))


LID_NEAR = 0.05  # |g| below which the first-order distance to a lid margin is trusted (tan units, ~3 degrees)


def _margin_distance(g: F64) -> F64:
    """Signed distance (px) to the zero level of ``g`` (padded grid), trusted only near it: far from a margin the
    eyeball's foreshortening near its silhouette would make ``g / |grad g|`` small although the margin is far."""
    gc = _crop(g)
    return np.where(np.abs(gc) < LID_NEAR, gc / grad_norm(g), np.sign(gc) * 1e3)


def lid_layers(lids: Lids, ec: EyeInCamera, N_pad: list[F64], sil_px: float) -> tuple[F32, F32, F32]:
    """Lid coverage, the shading of the eye under the lids, and the darkening of the lid margins (lashes).

    ``N_pad`` are the sphere normals (camera frame) on the one-pixel padded grid; ``sil_px`` sets the scale
    of the lid shadow and the lash line (the eyeball silhouette's minor semi-axis, px).
    """
    H = ec.head_rotation
    nh = [N_pad[0] * H[0, j] + N_pad[1] * H[1, j] + N_pad[2] * H[2, j] for j in range(3)]
    front = np.maximum(-nh[2], 1e-3)
    X = nh[0] / front - math.tan(math.radians(lids.center_deg[0]))
    Y = nh[1] / front - math.tan(math.radians(lids.center_deg[1]))
    ct, st = math.cos(math.radians(lids.tilt_deg)), math.sin(math.radians(lids.tilt_deg))
    X, Y = ct * X + st * Y, -st * X + ct * Y
    shape = 1.0 - (X / math.tan(math.radians(lids.half_width_deg))) ** 2
    g_up = -math.tan(math.radians(lids.upper_deg)) * shape - Y
    g_lo = Y - math.tan(math.radians(lids.lower_deg)) * shape
    sd_up = _margin_distance(g_up)
    sd_lo = _margin_distance(g_lo)
    lid_alpha = np.clip(0.5 + np.maximum(sd_up, sd_lo), 0.0, 1.0).astype(np.float32)
    w_shadow = max(0.06 * sil_px, 1.5)
    shade = 1.0 - lids.shadow * (
        np.exp(-np.maximum(-sd_up, 0.0) / w_shadow) + 0.4 * np.exp(-np.maximum(-sd_lo, 0.0) / w_shadow)
    )
    w_lash = max(0.03 * sil_px, 1.2)
    # each margin is a boundary of the opening only where the other lid does not cover
    lash_up = np.where(sd_lo < 0.5, np.exp(-np.abs(sd_up) / w_lash), 0.0)
    lash_lo = np.where(sd_up < 0.5, 0.5 * np.exp(-np.abs(sd_lo) / w_lash), 0.0)
    lash = lids.lash_darkening * np.maximum(lash_up, lash_lo)
    return lid_alpha, np.clip(shade, 0.0, 1.0).astype(np.float32), lash.astype(np.float32)


def composite_eye(img: F32, layers: EyeLayers) -> None:
    """Blend the eye over the backdrop in place."""
    h, w = layers.eye_alpha.shape
    region = img[layers.y0 : layers.y0 + h, layers.x0 : layers.x0 + w]
    region *= layers.backdrop_factor[..., None]
    region += layers.eye_alpha[..., None] * (layers.color - region)


# ------------------------------------------------------------------------------------------------ distractors


def draw_distractor(img: F32, camera: Intrinsics, app: Appearance, item: Disc | Bar) -> None:
    """Draw a dark disc or an instrument-like bar, anti-aliased and lit, in place."""
    if isinstance(item, Disc):
        (cx, cy), r = item.center_px, item.radius_px
        p0 = p1 = (cx, cy)
    else:
        p0, p1, r = item.p0_px, item.p1_px, item.half_width_px
    x0 = max(0, math.floor(min(p0[0], p1[0]) - r - 2))
    x1 = min(camera.width, math.ceil(max(p0[0], p1[0]) + r + 3))
    y0 = max(0, math.floor(min(p0[1], p1[1]) - r - 2))
    y1 = min(camera.height, math.ceil(max(p0[1], p1[1]) + r + 3))
    if x0 >= x1 or y0 >= y1:
        return
    xs = np.arange(x0, x1, dtype=np.float64)
    ys = np.arange(y0, y1, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    sx, sy = p1[0] - p0[0], p1[1] - p0[1]
    seg2 = sx * sx + sy * sy
    t = np.clip(((X - p0[0]) * sx + (Y - p0[1]) * sy) / seg2, 0.0, 1.0) if seg2 > 0 else np.zeros_like(X)
    qx, qy = X - (p0[0] + t * sx), Y - (p0[1] + t * sy)
    dist = np.sqrt(qx * qx + qy * qy)
    rr: F64 | float = r
    if isinstance(item, Bar) and item.taper > 0:  # a tip: the half width shrinks along the bar
        rr = r * (1.0 - item.taper * t)
    alpha = coverage(dist - rr)
    base = np.asarray(item.color, np.float32)
    if isinstance(item, Bar):
        shine = np.float32(item.shine) * np.exp(-((dist / rr - 0.35) / 0.25) ** 2).astype(np.float32)
        col = base + shine[..., None]
        if item.grain > 0:
            col = col * _grain(X, Y, item.grain)[..., None]
        if item.opacity < 1.0:
            alpha = alpha * np.float32(item.opacity)
    else:
        col = base * (1.0 - 0.25 * (dist / r) ** 2).astype(np.float32)[..., None]
    L = illumination(camera, app, xs, ys)
    col = col * L[..., None] * _gain(app)
    region = img[y0:y1, x0:x1]
    region += alpha[..., None] * (col - region)


def _grain(X: F64, Y: F64, strength: float) -> F32:
    """A deterministic fibrous brightness factor ``1 + strength * noise`` (cotton, paper) at pixels ``X, Y``."""
    h = np.sin(X * 12.9898 + Y * 78.233) * 43758.5453
    white = (h - np.floor(h) - 0.5).astype(np.float32)
    fibres = np.asarray(cv2.GaussianBlur(white, (0, 0), 1.2), dtype=np.float32) * np.float32(5.0)
    return np.asarray(1.0 + np.float32(strength) * fibres, dtype=np.float32)


# --------------------------------------------------------------------------------------------------- the sensor


def _unit_normal_lut() -> F32:
    """256 equiprobable quantiles of the standard normal, rescaled to unit variance: a byte -> a normal deviate."""
    z = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])
    return (z / z.std()).astype(np.float32)


UNIT_NORMAL_LUT = _unit_normal_lut()


def sensor_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> F32:
    """Zero-mean noise of standard deviation ``sigma``: uniform random bytes from ``rng`` mapped through the
    normal quantiles (a 256-level Gaussian, several times faster than drawing normal floats)."""
    raw = np.frombuffer(rng.bytes(int(np.prod(shape))), dtype=np.uint8).reshape(shape)
    return np.asarray(cv2.LUT(raw, UNIT_NORMAL_LUT * np.float32(sigma)), dtype=np.float32)


def finish(img: F32, app: Appearance, rng: np.random.Generator) -> U8:
    """Optics and sensor: blur, noise (from ``rng``), rounding to uint8, optional grayscale and JPEG."""
    if app.blur_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), app.blur_sigma_px), dtype=np.float32)
    if app.shot_noise > 0:
        noise = sensor_noise(rng, img.shape, 1.0)
        noise *= np.sqrt(app.noise_sigma**2 + app.shot_noise * np.maximum(img, 0.0))
        out = np.asarray(cv2.add(img, noise, dtype=cv2.CV_8U), dtype=np.uint8)
    elif app.noise_sigma > 0:
        noise = sensor_noise(rng, img.shape, app.noise_sigma)
        out = np.asarray(cv2.add(img, noise, dtype=cv2.CV_8U), dtype=np.uint8)  # rounds, saturates to 0..255
    else:
        out = np.asarray(cv2.convertScaleAbs(img), dtype=np.uint8)  # rounds (values are >= 0 here)
    if app.grayscale:
        out = np.asarray(cv2.cvtColor(cv2.cvtColor(out, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    if app.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(app.jpeg_quality)])
        if not ok:
            raise SynthError("JPEG encoding failed")
        out = np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), dtype=np.uint8)
    return out


# -------------------------------------------------------------------------------------------------------- truth


def _box_and_centroid(weights: F32, x0: int, y0: int) -> tuple[Box | None, tuple[float, float] | None]:
    mask = weights >= 0.5
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None, None
    box = (x0 + cols[0] - 0.5, y0 + rows[0] - 0.5, x0 + cols[-1] + 0.5, y0 + rows[-1] + 0.5)
    total = float(weights.sum(dtype=np.float64))
    h, w = weights.shape
    cx = float(weights.sum(axis=0, dtype=np.float64) @ np.arange(w)) / total + x0
    cy = float(weights.sum(axis=1, dtype=np.float64) @ np.arange(h)) / total + y0
    return (float(box[0]), float(box[1]), float(box[2]), float(box[3])), (cx, cy)


def make_truth(camera: Intrinsics, ec: EyeInCamera, layers: EyeLayers | None, frame: int) -> Truth:
    """Analytic truth (limbus ellipse, 3D pose) plus the boxes and sclera centre measured on the coverages."""
    C, n = ec.iris_center, ec.normal
    iris = conic_to_ellipse(project_circle_conic(camera.K, C, n, ec.iris_radius))
    uv = camera.project(C[None, :])[0]
    iris_box = sclera_box = sclera_center = None
    fraction = 0.0
    if layers is not None:
        iris_box, _ = _box_and_centroid(layers.iris_alpha, layers.x0, layers.y0)
        sclera_box, sclera_center = _box_and_centroid(layers.eye_alpha, layers.x0, layers.y0)
        fraction = min(1.0, float(layers.iris_alpha.sum(dtype=np.float64)) / (math.pi * iris.a * iris.b))
    return Truth(
        frame=frame,
        iris=iris,
        iris_center_px=(float(uv[0]), float(uv[1])),
        center_mm=(float(C[0]), float(C[1]), float(C[2])),
        normal=(float(n[0]), float(n[1]), float(n[2])),
        eyeball_center_mm=tuple(float(v) for v in ec.eyeball_center),  # type: ignore[arg-type]
        iris_radius_mm=ec.iris_radius,
        pupil_radius_mm=ec.pupil_radius,
        iris_visible_fraction=fraction,
        iris_box=iris_box,
        sclera_box=sclera_box,
        sclera_center_px=sclera_center,
    )
