"""Batched camera rendering in pure JAX: a ray caster over the scene's primitive geoms.

Why a ray caster of our own: MJX's batch renderer (`mjx.render`) exists only for the Warp
implementation on NVIDIA GPUs, while tests and CI run on CPU. The scene is a handful of analytic
primitives (box, plane, capsule, cylinder, sphere; no meshes), so exact ray-primitive intersection
for every (ray, geom) pair is cheap and vectorises over pixels, geoms and worlds alike.

Camera model (MuJoCo's): the camera looks along -z of its frame, y is up, x is right; `fovy` is the
vertical field of view; pixel (row, col) looks through the centre of its cell, row 0 at the top.
Visibility follows `mj_ray`: geoms in the rendered groups (MuJoCo's default 0, 1, 2), alpha > 0,
one-sided planes clipped to their size. Hits at distance >= 0 from the camera count.

Shading: Lambertian, the model's lights taken as directional (their `dir`, `diffuse`), plus the
headlight (diffuse along the view ray, ambient), no shadows. Colours are `geom_rgba`, or the
material's rgba (times the mean texel of its texture) where the geom keeps the default rgba, as
MuJoCo's renderer does. Translucent geoms (0 < alpha < 1: the glass panel) are composited once over
the nearest opaque hit behind them, so the wrist camera sees the buck through the glass; depth and
geom id report the first hit, translucent or not, which is what `mj_ray` returns.

The renderer reads only `geom_xpos`, `geom_xmat`, `cam_xpos`, `cam_xmat` of an `mjx.Data`, so any
implementation's data works once its kinematics and `camlight` are current (`pose_data`).

Culling. Every ray is tested against every geom, so the cost is rays x geoms. The side camera sees
the panel edge and the buck, the wrist camera the panel, the buck and the tool: most arm links are
in neither view. `Renderer.build(..., cull_qpos=...)` gives each camera a fast set of geoms: those
whose bounding sphere, grown by `cull_margin`, meets the camera's view frustum at any of the given
configurations. Rendering checks at run time whether any geom outside a camera's fast set can be
seen (its bounding sphere meets the frustum); only if none can is the fast set used, so every ray
hits what it hits in the full scene (colours agree up to float rounding: the two are different
XLA programs). `render_batch` takes that decision once for a whole batch (one real branch, where
a vmapped per-world `cond` would run both sides).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

_GT = mujoco.mjtGeom
SUPPORTED_TYPES = (
    _GT.mjGEOM_PLANE,
    _GT.mjGEOM_SPHERE,
    _GT.mjGEOM_CAPSULE,
    _GT.mjGEOM_CYLINDER,
    _GT.mjGEOM_BOX,
)
BACKGROUND = np.array([0.16, 0.17, 0.19], np.float32)  # rays that hit nothing
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's geom rgba default
_NO_HIT = np.float32(np.inf)


class Frame(NamedTuple):
    """One camera image. rgb: uint8 (H, W, 3); dist: float32 (H, W), distance along the unit view
    ray to the first hit, -1 where nothing is hit (mj_ray's convention); geom_id: int32 (H, W),
    the first hit's geom, -1 for none; opaque_id: int32 (H, W), the first opaque geom (what shows
    through the glass)."""

    rgb: jax.Array
    dist: jax.Array
    geom_id: jax.Array
    opaque_id: jax.Array


@dataclasses.dataclass(frozen=True)
class _GeomClass:
    """Visible geoms of one type, intersected together (static numpy)."""

    geom_type: int
    ids: np.ndarray  # (n,) geom ids
    size: np.ndarray  # (n, 3)
    translucent: np.ndarray  # (n,) bool: 0 < alpha < 1, composited over what lies behind


@dataclasses.dataclass(frozen=True, eq=False)
class Renderer:
    """Static render tables for one compiled model (host numpy; built once, never traced).

    Use `Renderer.build(mj_model, ...)`, then the pure functions `render` (one camera),
    `render_rgb` (every camera of one world), `render_batch` (of a batch), `cast` (any rays).
    """

    cameras: tuple[str, ...]
    cam_ids: np.ndarray  # (ncam,) model camera ids, in `cameras` order
    height: int
    width: int
    ray_dirs_cam: np.ndarray  # (ncam, H * W, 3) unit view rays in each camera's frame
    classes: tuple[_GeomClass, ...]  # visible geoms by type
    fast_classes: tuple[tuple[_GeomClass, ...], ...]  # (ncam,) each camera's fast set, by type
    culled: tuple[np.ndarray, ...]  # (ncam,) visible geoms left out of each camera's fast set
    bound_radius: np.ndarray  # (ngeom,) bounding-sphere radius about geom_xpos (inf: planes)
    frustum_normals: np.ndarray  # (ncam, 4, 3) outward unit normals of the side planes, cam frame
    has_translucent: bool
    geom_type: np.ndarray  # (ngeom,) mjtGeom of every model geom
    geom_size: np.ndarray  # (ngeom, 3)
    geom_rgb: np.ndarray  # (ngeom, 3) linear colour, material applied
    geom_alpha: np.ndarray  # (ngeom,)
    light_dirs: np.ndarray  # (nlight, 3) unit directions the light travels, world frame
    light_diffuse: np.ndarray  # (nlight, 3)
    head_diffuse: np.ndarray  # (3,)
    ambient: np.ndarray  # (3,)

    @classmethod
    def build(
        cls,
        m: mujoco.MjModel,
        cameras: tuple[str, ...] = ("wrist", "side"),
        height: int = 128,
        width: int = 128,
        geom_groups: tuple[int, ...] = (0, 1, 2),
        cull_qpos: np.ndarray | None = None,
        cull_margin: float = 0.1,
    ) -> Renderer:
        """Reads geoms, materials, lights and camera intrinsics from `m`.

        geom_groups: rendered geom groups (MuJoCo's viewer shows 0-2 by default). Collision-less
        visual geoms (the arm, group 2) are drawn: they are what the robot looks like.
        cull_qpos: (n, nq) configurations spanning the expected motion; each camera's fast set is
        the geoms whose bounding sphere, grown by `cull_margin` (m), meets its frustum at any of
        them. None: no culling (every camera renders every geom).
        """
        cam_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras])
        if (cam_ids < 0).any():
            raise ValueError(f"cameras {cameras}: not all exist in the model")
        if np.any(m.cam_sensorsize[cam_ids] > 0):
            raise ValueError("cameras with sensorsize/intrinsics are not supported; use fovy")
        if np.any(m.light_bodyid != 0) or np.any(m.light_mode != 0):
            raise ValueError("only world-fixed lights are supported (they are taken as fixed)")
        dirs = np.stack([camera_rays(float(m.cam_fovy[c]), height, width) for c in cam_ids])

        rgba = m.geom_rgba.astype(np.float32).copy()
        for g in range(m.ngeom):
            mat = m.geom_matid[g]
            if mat >= 0 and np.allclose(rgba[g], _DEFAULT_RGBA):
                rgba[g] = m.mat_rgba[mat]
                tex = m.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB]
                if tex >= 0:  # textures are not sampled: their mean colour tints the material
                    rgba[g, :3] *= _mean_texel(m, tex)
        visible = np.isin(m.geom_group, geom_groups) & (rgba[:, 3] > 0)
        unsupported = set(m.geom_type[visible]) - {int(t) for t in SUPPORTED_TYPES}
        if unsupported:
            names = [mujoco.mjtGeom(t).name for t in sorted(unsupported)]
            raise ValueError(f"geom types {names} are not supported by the ray caster")

        def by_type(mask: np.ndarray) -> tuple[_GeomClass, ...]:
            classes = []
            for t in SUPPORTED_TYPES:
                ids = np.flatnonzero(mask & (m.geom_type == t))
                if ids.size:
                    size = m.geom_size[ids].astype(np.float32)
                    classes.append(_GeomClass(int(t), ids, size, rgba[ids, 3] < 1.0))
            return tuple(classes)

        radius = _bound_radius(m)
        normals = np.stack([_frustum_normals(float(m.cam_fovy[c]), height, width) for c in cam_ids])
        fast = [visible.copy() for _ in cam_ids]
        if cull_qpos is not None:
            seen = _seen_at(m, cam_ids, normals, radius + cull_margin, np.atleast_2d(cull_qpos))
            fast = [visible & seen[k] for k in range(len(cam_ids))]

        lights = np.asarray(m.light_dir, np.float32).reshape(-1, 3)
        lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
        head = m.vis.headlight
        return cls(
            cameras=tuple(cameras),
            cam_ids=cam_ids,
            height=height,
            width=width,
            ray_dirs_cam=dirs.astype(np.float32),
            classes=by_type(visible),
            fast_classes=tuple(by_type(f) for f in fast),
            culled=tuple(np.flatnonzero(visible & ~f) for f in fast),
            bound_radius=radius.astype(np.float32),
            frustum_normals=normals.astype(np.float32),
            has_translucent=bool(np.any(visible & (rgba[:, 3] < 1.0))),
            geom_type=m.geom_type.copy(),
            geom_size=m.geom_size.astype(np.float32),
            geom_rgb=rgba[:, :3],
            geom_alpha=rgba[:, 3],
            light_dirs=lights,
            light_diffuse=np.asarray(m.light_diffuse, np.float32).reshape(-1, 3),
            head_diffuse=np.asarray(head.diffuse, np.float32) * float(head.active),
            ambient=np.asarray(head.ambient, np.float32)
            + np.asarray(m.light_ambient, np.float32).reshape(-1, 3).sum(0),
        )


def _mean_texel(m: mujoco.MjModel, tex: int) -> np.ndarray:
    n, c = m.tex_height[tex] * m.tex_width[tex], m.tex_nchannel[tex]
    data = m.tex_data[m.tex_adr[tex] : m.tex_adr[tex] + n * c].reshape(n, c)
    return data[:, :3].mean(0).astype(np.float32) / 255.0


def _bound_radius(m: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) radius of a sphere about each geom's centre that contains it; inf for planes."""
    s = m.geom_size.astype(np.float64)
    radius = np.full(m.ngeom, np.inf)
    kind = m.geom_type
    radius[kind == _GT.mjGEOM_SPHERE] = s[kind == _GT.mjGEOM_SPHERE, 0]
    cap = kind == _GT.mjGEOM_CAPSULE
    radius[cap] = s[cap, 0] + s[cap, 1]
    cyl = kind == _GT.mjGEOM_CYLINDER
    radius[cyl] = np.hypot(s[cyl, 0], s[cyl, 1])
    box = kind == _GT.mjGEOM_BOX
    radius[box] = np.linalg.norm(s[box], axis=1)
    return radius


def _frustum_normals(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(4, 3) outward unit normals, in the camera frame, of the planes through the camera centre
    that bound its view (right, left, top, bottom); the view lies on their negative side."""
    tan_y = np.tan(np.deg2rad(fovy_deg) / 2.0)
    tan_x = tan_y * width / height
    n = np.array([[1, 0, tan_x], [-1, 0, tan_x], [0, 1, tan_y], [0, -1, tan_y]], np.float64)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _may_see(xp, cam_pos, cam_mat, normals, centres, radius):
    """Whether spheres (centres (n, 3), radius (n,)) can meet a camera's view: not wholly behind
    the camera nor outside a side plane. Conservative (true for some spheres outside a corner).
    Works on numpy or jax arrays (`xp`)."""
    p = (centres - cam_pos) @ cam_mat  # camera frame: columns of cam_mat are its axes
    behind = p[:, 2] > radius  # the view looks along -z
    outside = xp.any(p @ normals.T > radius[:, None], axis=1)
    return ~(behind | outside)


def _seen_at(m, cam_ids, normals, radius, qpos) -> np.ndarray:
    """(ncam, ngeom) bool: geom may be seen by the camera at any of the (n, nq) configurations."""
    d = mujoco.MjData(m)
    seen = np.zeros((len(cam_ids), m.ngeom), bool)
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        for k, c in enumerate(cam_ids):
            mat = d.cam_xmat[c].reshape(3, 3)
            seen[k] |= _may_see(np, d.cam_xpos[c], mat, normals[k], d.geom_xpos, radius)
    return seen


def camera_rays(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Unit view rays (H * W, 3) in the camera frame, row-major from the top-left pixel."""
    tan_half = np.tan(np.deg2rad(fovy_deg) / 2.0)
    cols = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_half * width / height
    rows = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_half
    u, v = np.meshgrid(cols, rows)  # (H, W) each
    d = np.stack([u, v, -np.ones_like(u)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- intersection
# Each function takes the ray origin o = (ox, oy, oz), each (n, 1), and directions d = (dx, dy, dz),
# each (n, R), in the local frames of n geoms of one type, with sizes s = (s0, s1, s2), each
# (n, 1), and returns the nearest hit distance t >= 0, (n, R), inf where there is none. All rays of
# a camera share one origin. Components are separate (n, R) arrays with rays along the minor axis
# so that XLA fuses every formula into long elementwise loops, with no (..., 3) intermediates.


def _first_positive(t_near, t_far, hit):
    t = jnp.where(t_near >= 0, t_near, t_far)
    return jnp.where(hit & (t >= 0), t, _NO_HIT)


def _quadratic(a, half_b, c):
    """Roots of a t^2 + 2 half_b t + c; (near, far, real)."""
    disc = half_b * half_b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    real = (disc >= 0) & (a > 1e-12)
    inv_a = 1.0 / jnp.where(real, a, 1.0)
    return (-half_b - sq) * inv_a, (-half_b + sq) * inv_a, real


def _ray_plane(o, d, s):
    # one-sided, like mj_ray: only rays travelling towards -z (seeing the front face) hit
    ox, oy, oz = o
    dx, dy, dz = d
    toward = dz < -1e-12
    t = -oz / jnp.where(toward, dz, -1.0)
    inside = lambda p, half: (half <= 0) | (jnp.abs(p) <= half)  # size 0: unbounded
    hit = toward & (t >= 0) & inside(ox + t * dx, s[0]) & inside(oy + t * dy, s[1])
    return jnp.where(hit, t, _NO_HIT)


def _ray_sphere_at(o, d, radius, z_centre):
    ox, oy, oz = o[0], o[1], o[2] - z_centre
    half_b = ox * d[0] + oy * d[1] + oz * d[2]
    near, far, real = _quadratic(1.0, half_b, ox * ox + oy * oy + oz * oz - radius * radius)
    return _first_positive(near, far, real)


def _ray_sphere(o, d, s):
    return _ray_sphere_at(o, d, s[0], 0.0)


def _ray_side(o, d, radius, half_height):
    """Lateral surface of the z-axis cylinder of `radius`, |z| <= half_height."""
    ox, oy, oz = o
    dx, dy, dz = d
    near, far, real = _quadratic(
        dx * dx + dy * dy, ox * dx + oy * dy, ox * ox + oy * oy - radius * radius
    )
    ok = lambda t: real & (t >= 0) & (jnp.abs(oz + t * dz) <= half_height)
    return jnp.minimum(jnp.where(ok(near), near, _NO_HIT), jnp.where(ok(far), far, _NO_HIT))


def _ray_capsule(o, d, s):
    radius, half = s[0], s[1]
    caps = jnp.minimum(_ray_sphere_at(o, d, radius, half), _ray_sphere_at(o, d, radius, -half))
    return jnp.minimum(_ray_side(o, d, radius, half), caps)


def _ray_cylinder(o, d, s):
    ox, oy, oz = o
    dx, dy, dz = d
    radius, half = s[0], s[1]
    inv_dz = 1.0 / jnp.where(jnp.abs(dz) > 1e-12, dz, 1e-12)
    t = _ray_side(o, d, radius, half)
    for sign in (1.0, -1.0):  # the two flat caps
        t_cap = (sign * half - oz) * inv_dz
        px, py = ox + t_cap * dx, oy + t_cap * dy
        on_cap = (t_cap >= 0) & (px * px + py * py <= radius * radius)
        t = jnp.minimum(t, jnp.where(on_cap, t_cap, _NO_HIT))
    return t


def _ray_box(o, d, s):
    # slabs; a zero direction component gets a huge inverse, which keeps the slab test exact
    t_near, t_far = -_NO_HIT, _NO_HIT
    for ok, dk, sk in zip(o, d, s, strict=True):
        inv = 1.0 / jnp.where(jnp.abs(dk) > 1e-12, dk, 1e-12)
        t1, t2 = (-sk - ok) * inv, (sk - ok) * inv
        t_near = jnp.maximum(t_near, jnp.minimum(t1, t2))
        t_far = jnp.minimum(t_far, jnp.maximum(t1, t2))
    return _first_positive(t_near, t_far, t_near <= t_far)


_INTERSECT = {
    int(_GT.mjGEOM_PLANE): _ray_plane,
    int(_GT.mjGEOM_SPHERE): _ray_sphere,
    int(_GT.mjGEOM_CAPSULE): _ray_capsule,
    int(_GT.mjGEOM_CYLINDER): _ray_cylinder,
    int(_GT.mjGEOM_BOX): _ray_box,
}


def _min_hit(t, ids):
    """(t, geom) of the nearest hit over axis 0 of (n, R) arrays, ties to the lower geom id.

    One variadic reduction, so the producer of `t` is fused into it and read once."""

    def pick(a, b):
        take_a = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
        return jnp.where(take_a, a[0], b[0]), jnp.where(take_a, a[1], b[1])

    init = (jnp.array(_NO_HIT, t.dtype), jnp.array(np.iinfo(np.int32).max, jnp.int32))
    t_min, g_min = jax.lax.reduce((t, ids), init, pick, (0,))
    return t_min, jnp.where(jnp.isfinite(t_min), g_min, -1)


def _nearest(classes: tuple[_GeomClass, ...], data: mjx.Data, origin, dirs):
    """Nearest opaque and nearest translucent hit of each ray: (t, geom) pairs, (R,) each, with
    t = inf and geom = -1 where there is none. One intersection pass serves both, and each kind
    takes one (t, geom) reduction over all its geoms: 10% faster on an H100 at 4,096 worlds than a
    min and an argmin per geom type, the same on CPU (experiments/RESULTS.md)."""
    nray = dirs.shape[0]
    parts = {False: ([], []), True: ([], [])}
    for gc in classes:  # a few geom types: a static loop, each vectorised over geoms x rays
        mat = data.geom_xmat[gc.ids]  # (n, 3, 3), local -> world
        o_local = jnp.einsum("nkj,nk->nj", mat, origin[None] - data.geom_xpos[gc.ids])
        d_world = [dirs[:, k][None, :] for k in range(3)]  # (1, R) each
        d_local = [sum(d_world[k] * mat[:, k, j, None] for k in range(3)) for j in range(3)]
        o = [o_local[:, j, None] for j in range(3)]
        size = [jnp.asarray(gc.size[:, j, None]) for j in range(3)]
        t = _INTERSECT[gc.geom_type](o, d_local, size)  # (n, R)
        for glass in (False, True):
            cols = np.flatnonzero(gc.translucent == glass)
            if cols.size:
                parts[glass][0].append(t[cols])
                parts[glass][1].append(gc.ids[cols])
    out = []
    for glass in (False, True):
        ts, ids = parts[glass]
        if not ts:
            out.append((jnp.full(nray, _NO_HIT), jnp.full(nray, -1, jnp.int32)))
            continue
        t = jnp.concatenate(ts)  # (n, R)
        # a broadcast, not an (n, R) constant: XLA fuses it into the reduction
        ids = jnp.broadcast_to(jnp.asarray(np.concatenate(ids), jnp.int32)[:, None], t.shape)
        out.append(_min_hit(t, ids))
    return out[0], out[1]


def _normal(r: Renderer, data: mjx.Data, origin, dirs, t, geom):
    """World-frame unit normal (R, 3) at each hit, facing the ray; zeros where nothing is hit."""
    g = jnp.maximum(geom, 0)
    pos, mat = data.geom_xpos[g], data.geom_xmat[g]  # (R, 3), (R, 3, 3)
    hit_point = origin[None] + jnp.where(jnp.isfinite(t), t, 0.0)[:, None] * dirs
    p = jnp.einsum("rkj,rk->rj", mat, hit_point - pos)
    size = jnp.asarray(r.geom_size)[g]
    gtype = jnp.asarray(r.geom_type)[g]
    z_axis = jnp.zeros_like(p).at[:, 2].set(1.0)
    radial = p.at[:, 2].set(0.0)
    capsule_axis = p.at[:, 2].add(-jnp.clip(p[:, 2], -size[:, 1], size[:, 1]))
    on_cap = (size[:, 1] - jnp.abs(p[:, 2])) < (size[:, 0] - jnp.linalg.norm(radial, axis=1))
    cylinder = jnp.where(on_cap[:, None], z_axis * jnp.sign(p[:, 2:3]), radial)
    face = jnp.argmin(size - jnp.abs(p), axis=1)  # the box face nearest the hit point
    box = jax.nn.one_hot(face, 3) * jnp.sign(p)
    by_type = {
        _GT.mjGEOM_PLANE: z_axis,
        _GT.mjGEOM_SPHERE: p,
        _GT.mjGEOM_CAPSULE: capsule_axis,
        _GT.mjGEOM_CYLINDER: cylinder,
        _GT.mjGEOM_BOX: box,
    }
    n_local = jnp.select([gtype[:, None] == int(k) for k in by_type], list(by_type.values()))
    n_local = n_local / jnp.maximum(jnp.linalg.norm(n_local, axis=1, keepdims=True), 1e-12)
    n = jnp.einsum("rjk,rk->rj", mat, n_local)
    n = jnp.where(jnp.sum(n * dirs, axis=1, keepdims=True) > 0, -n, n)
    return jnp.where((geom >= 0)[:, None], n, 0.0)


def _shade(r: Renderer, normal, dirs, geom):
    """Lambertian colour (R, 3) in [0, 1]; the background where nothing is hit."""
    lambert = jnp.maximum(-normal @ jnp.asarray(r.light_dirs).T, 0.0)  # (R, nlight)
    light = jnp.asarray(r.ambient) + lambert @ jnp.asarray(r.light_diffuse)
    light = light + jnp.maximum(-jnp.sum(normal * dirs, axis=1, keepdims=True), 0.0) * jnp.asarray(
        r.head_diffuse
    )
    colour = jnp.clip(jnp.asarray(r.geom_rgb)[jnp.maximum(geom, 0)] * light, 0.0, 1.0)
    return jnp.where((geom >= 0)[:, None], colour, jnp.asarray(BACKGROUND))


def cast(
    r: Renderer,
    data: mjx.Data,
    origin: jax.Array,
    dirs: jax.Array,
    classes: tuple[_GeomClass, ...] | None = None,
):
    """Casts rays from `origin` (3,) along unit `dirs` (R, 3), world frame, against `classes`
    (default: every visible geom).

    Returns rgb float32 (R, 3) in [0, 1], dist float32 (R,) with -1 for no hit, the first hit's
    geom int32 (R,) and the first opaque geom int32 (R,), -1 for none.
    """
    classes = r.classes if classes is None else classes
    (t_opaque, g_opaque), (t_glass, g_glass) = _nearest(classes, data, origin, dirs)
    colour = _shade(r, _normal(r, data, origin, dirs, t_opaque, g_opaque), dirs, g_opaque)
    t_first, g_first = t_opaque, g_opaque
    if r.has_translucent:
        glass = _shade(r, _normal(r, data, origin, dirs, t_glass, g_glass), dirs, g_glass)
        in_front = t_glass < t_opaque
        alpha = jnp.where(in_front, jnp.asarray(r.geom_alpha)[jnp.maximum(g_glass, 0)], 0.0)
        colour = alpha[:, None] * glass + (1.0 - alpha[:, None]) * colour
        t_first = jnp.where(in_front, t_glass, t_opaque)
        g_first = jnp.where(in_front, g_glass, g_opaque)
    dist = jnp.where(g_first >= 0, t_first, -1.0)
    return colour, dist, g_first, g_opaque


def render(r: Renderer, data: mjx.Data, camera: str, fast: bool = False) -> Frame:
    """Renders one camera of one world. Vmap over worlds for a batch.

    fast: intersect only the camera's fast set; exact only where `needs_full` is false."""
    k = r.cameras.index(camera)
    cam = int(r.cam_ids[k])
    origin, cam_mat = data.cam_xpos[cam], data.cam_xmat[cam]
    dirs = jnp.asarray(r.ray_dirs_cam[k]) @ cam_mat.T  # camera frame -> world
    classes = r.fast_classes[k] if fast else r.classes
    colour, dist, geom, opaque = cast(r, data, origin, dirs, classes)
    shape = (r.height, r.width)
    rgb = jnp.round(colour * 255.0).astype(jnp.uint8).reshape(*shape, 3)
    return Frame(rgb, dist.reshape(shape), geom.reshape(shape), opaque.reshape(shape))


def needs_full(r: Renderer, data: mjx.Data) -> jax.Array:
    """bool (): whether a geom outside some camera's fast set may be in that camera's view, so
    that the fast sets would not give the full scene's images (one world)."""
    flags = [jnp.zeros((), bool)]
    for k, ids in enumerate(r.culled):
        if ids.size:
            cam = int(r.cam_ids[k])
            seen = _may_see(
                jnp,
                data.cam_xpos[cam],
                data.cam_xmat[cam],
                jnp.asarray(r.frustum_normals[k]),
                data.geom_xpos[ids],
                jnp.asarray(r.bound_radius[ids]),
            )
            flags.append(jnp.any(seen))
    return jnp.any(jnp.stack(flags))


def _images(r: Renderer, data: mjx.Data, fast: bool) -> dict[str, jax.Array]:
    return {name: render(r, data, name, fast).rgb for name in r.cameras}


def _culls(r: Renderer) -> bool:
    return any(ids.size for ids in r.culled)


def render_rgb(r: Renderer, data: mjx.Data) -> tuple[dict[str, jax.Array], jax.Array]:
    """Every camera of one world: ({camera: uint8 (H, W, 3)}, bool () whether the full geom
    sets were needed). The choice is a `cond`, a real branch for one world or under `lax.map`;
    vmapped it would run both sides, so batches use `render_batch`."""
    if not _culls(r):
        return _images(r, data, fast=False), jnp.ones((), bool)
    full = needs_full(r, data)
    images = jax.lax.cond(
        full,
        lambda d: _images(r, d, fast=False),
        lambda d: _images(r, d, fast=True),
        data,
    )
    return images, full


def render_batch(r: Renderer, data: mjx.Data) -> tuple[dict[str, jax.Array], jax.Array]:
    """Every camera of every world of a batched `data` (leading axis N): ({camera: uint8
    (N, H, W, 3)}, bool () whether the full geom sets were used). One decision for the batch:
    the fast sets are used only if they give every world its full images."""
    if not _culls(r):
        return jax.vmap(lambda d: _images(r, d, fast=False))(data), jnp.ones((), bool)
    full = jnp.any(jax.vmap(lambda d: needs_full(r, d))(data))
    images = jax.lax.cond(
        full,
        jax.vmap(lambda d: _images(r, d, fast=False)),
        jax.vmap(lambda d: _images(r, d, fast=True)),
        data,
    )
    return images, full


def pose_data(m: mjx.Model, template: mjx.Data, qpos: jax.Array) -> mjx.Data:
    """Geom and camera poses at `qpos`, from a JAX-impl model and a data of it.

    Rendering needs only kinematics and camlight; computing them from qpos keeps images exact for
    the post-step state and independent of the implementation that stepped the physics.
    """
    d = mjx.kinematics(m, template.replace(qpos=qpos))
    return mjx.camlight(m, d)
