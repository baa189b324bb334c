"""A pure-JAX ray-cast renderer of one MuJoCo camera: RGB pixels and geom segmentation.

Every pixel casts one ray through its centre (as OpenGL rasterisation samples pixel
centres) against every visible geom, analytically per primitive type. What is drawn:

* the camera's pose from `data.cam_xpos/cam_xmat` (all MuJoCo camera modes, via
  `mjx.camlight`) and its vertical field of view `cam_fovy`;
* geoms of groups 0-2 with non-zero alpha (MuJoCo's default `mjvOption`), each in its
  material colour, or its own rgba where that was set explicitly;
* 2D textures on planes (the DMC floor's checker-and-grid), sampled from the model's
  own texture data with the material's `texrepeat`;
* the skybox's vertical gradient, read from the model's skybox texture;
* diffuse lighting: the headlight plus every model light (directional, or spot with
  its cutoff cone and exponent, at the light's pose, following `trackcom` lights via the body's subtree COM).

Approximated: reflective materials are dimmed by (1 - reflectance) instead of
mirroring the scene. Left out, by design (document changes in docs/DESIGN.md): shadows,
specular highlights, haze, skybox star marks, tendons (ball_in_cup's 3 mm
string is sub-pixel at 84x84), meshes and height fields (no task here uses them:
building a renderer for a model that has visible ones raises). Visible sites
(groups 0-2, non-zero alpha: finger turn's target and tip) are drawn like geoms of
their type, in their own or their material's colour.

Static structure (which geoms, their types, colours) is read once from the
`mujoco.MjModel` in Python; only poses come from the traced `mjx.Data`, so the
renderer jits, vmaps and runs on CPU, GPU and TPU.

Colour shifts (DMC-GB's settings, `envs/colors.py`): built with a `ColorProbe`, `rgb(data,
setting)` takes a traced (4, 3) setting and recolours the floor's checker texels (each texel is
the setting's rgb1, rgb2 or the kept mark colour, as MuJoCo's compiled texture would be), the
`self` material's geoms and sites, and the skybox gradient (its rgb1 weight per texel times the
change of rgb1). Without a setting the image is computed exactly as without a probe.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from cibc_jax.envs.raycast import _BIG, _EPS, _HFIELD, _INTERSECT, _MESH

_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


# --------------------------------------------------------------------------------------
# Static scene description.
# --------------------------------------------------------------------------------------

def _material_colours(rgba, mat: int) -> bool:
    """MuJoCo's rule: an object takes its material's rgba unless it set its own."""
    return mat >= 0 and np.allclose(np.asarray(rgba, np.float32), _DEFAULT_GEOM_RGBA)


def _rgba(m: mujoco.MjModel, rgba, mat: int) -> np.ndarray:
    return np.asarray(m.mat_rgba[mat] if _material_colours(rgba, mat) else rgba, np.float32)


def _geom_rgba(m: mujoco.MjModel, i: int) -> np.ndarray:
    return _rgba(m, m.geom_rgba[i], m.geom_matid[i])


def _site_rgba(m: mujoco.MjModel, i: int) -> np.ndarray:
    return _rgba(m, m.site_rgba[i], m.site_matid[i])


def visible_objects(model: mujoco.MjModel) -> tuple[list[int], list[int]]:
    """(geom ids, site ids) the camera draws: groups 0-2 with a non-zero alpha (MuJoCo's default
    `mjvOption`), as the renderer draws them and the probe's content targets follow them."""
    geoms = [i for i in range(model.ngeom) if model.geom_group[i] < 3 and _geom_rgba(model, i)[3] > 0]
    sites = [i for i in range(model.nsite) if model.site_group[i] < 3 and _site_rgba(model, i)[3] > 0]
    return geoms, sites


def _texture_2d(m: mujoco.MjModel, mat: int) -> int:
    """Id of the material's 2D (RGB role) texture, or -1."""
    if mat < 0:
        return -1
    texid = np.atleast_1d(m.mat_texid[mat])
    tex = int(texid[1]) if texid.size > 1 else int(texid[0])  # role 1 = mjTEXROLE_RGB
    if tex < 0 or m.tex_type[tex] != mujoco.mjtTexture.mjTEXTURE_2D:
        return -1
    return tex


def texture_bytes(m: mujoco.MjModel, tex: int) -> np.ndarray:
    """A texture's RGB bytes as the compiled model holds them: uint8 (H, W, 3)."""
    h, w, c = int(m.tex_height[tex]), int(m.tex_width[tex]), int(m.tex_nchannel[tex])
    adr = int(m.tex_adr[tex])
    return np.asarray(m.tex_data[adr: adr + h * w * c]).reshape(h, w, c)[..., :3]


def _texture_pixels(m: mujoco.MjModel, tex: int) -> np.ndarray:
    return texture_bytes(m, tex).astype(np.float32) / 255.0


@dataclasses.dataclass(frozen=True)
class _GeomGroup:
    """Visible geoms (or sites) of one primitive type."""
    geom_type: int
    ids: np.ndarray      # (G,) geom ids, or site ids where `site`
    objects: np.ndarray  # (G,) object index: the geom id, or ngeom + site id
    site: bool = False



class Renderer:
    """Renders `mjx.Data` from one camera of a model.

    Args:
      model: the compiled `mujoco.MjModel` (only static fields are read).
      height, width: image size in pixels.
      camera_id: the camera to render (DMC pixel RL uses camera 0; quadruped 2).
      colors: a `colors.ColorProbe` of the model, for `rgb(data, setting)`; None: no colour shifts.

    Raises:
      ValueError: for a camera id out of range, or visible mesh/height-field geoms.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, camera_id: int = 0, colors=None):
        if not 0 <= camera_id < model.ncam:
            raise ValueError(f"camera_id {camera_id} out of range: the model has {model.ncam} cameras")
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        self.height, self.width, self.camera_id = int(height), int(width), int(camera_id)
        visible, sites = visible_objects(model)
        unsupported = [i for i in visible if model.geom_type[i] in (_MESH, _HFIELD)]
        if unsupported:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in unsupported]
            raise ValueError(f"the ray-cast renderer does not draw meshes or height fields: {names}")
        # Sites are drawn as MuJoCo draws them by default (groups 0-2, non-zero alpha): finger turn's
        # target and tip, quadruped's pupils. They occlude geoms but are not geoms in `segmentation`.
        self.ngeom = int(model.ngeom)
        groups = []
        for t in _INTERSECT:
            ids = [i for i in visible if model.geom_type[i] == t]
            if ids:
                groups.append(_GeomGroup(t, np.array(ids, np.int32), np.array(ids, np.int32)))
            site_ids = [i for i in sites if model.site_type[i] == t]
            if site_ids:
                groups.append(_GeomGroup(t, np.array(site_ids, np.int32),
                                         self.ngeom + np.array(site_ids, np.int32), site=True))
        self.groups = tuple(groups)
        self.geom_order = (np.concatenate([g.ids for g in self.groups if not g.site])
                           if any(not g.site for g in self.groups) else np.zeros(0, np.int32))
        self.object_size = jnp.asarray(np.concatenate([model.geom_size, model.site_size]), jnp.float32)
        self.geom_rgb = jnp.asarray(np.stack([_geom_rgba(model, i)[:3] for i in range(model.ngeom)]
                                             + [_site_rgba(model, i)[:3] for i in range(model.nsite)]))

        # 2D textures: one stacked table, indexed per geom (at most a few textures per model).
        tex_of_geom = [_texture_2d(model, int(model.geom_matid[i])) for i in range(model.ngeom)]
        textures = sorted({t for t in tex_of_geom if t >= 0})
        if textures:
            th = max(int(model.tex_height[t]) for t in textures)
            tw = max(int(model.tex_width[t]) for t in textures)
            table = np.zeros((len(textures), th, tw, 3), np.float32)
            for k, t in enumerate(textures):
                px = _texture_pixels(model, t)
                table[k, :px.shape[0], :px.shape[1]] = px
            self.tex_table = jnp.asarray(table)
            self.tex_shape = jnp.asarray([[model.tex_height[t], model.tex_width[t]] for t in textures], jnp.int32)
        else:
            self.tex_table = jnp.zeros((1, 1, 1, 3))
            self.tex_shape = jnp.ones((1, 2), jnp.int32)
        self.geom_tex = jnp.asarray([textures.index(t) if t >= 0 else -1 for t in tex_of_geom] + [-1] * model.nsite,
                                    jnp.int32)
        repeat = np.ones((model.ngeom + model.nsite, 2), np.float32)
        for i in range(model.ngeom):
            mat = model.geom_matid[i]
            if tex_of_geom[i] >= 0:
                rep = np.asarray(model.mat_texrepeat[mat], np.float32)
                # texuniform: repeats per unit length; else per whole object (2*half-size).
                repeat[i] = rep if model.mat_texuniform[mat] else rep / np.maximum(2 * model.geom_size[i, :2], _EPS)
        self.geom_texrepeat = jnp.asarray(repeat)

        # Skybox: MuJoCo's builtin gradient cube (faces +X,-X,+Y,-Y,+Z,-Z; +Y is up in the
        # texture). Keep the vertical profile of a side face and the up/down face centres.
        profile = np.zeros((2, 3), np.float32)
        zenith, nadir = np.zeros(3, np.float32), np.zeros(3, np.float32)
        for t in range(model.ntex):
            if model.tex_type[t] == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
                px = _texture_pixels(model, t)
                face = px.shape[1]
                faces = px.reshape(-1, face, face, 3)
                if faces.shape[0] == 6:
                    profile = np.median(faces[0], axis=1)  # (face, 3), top row first
                    c = face // 2
                    zenith, nadir = faces[2, c, c], faces[3, c, c]
                break
        self.sky_profile = jnp.asarray(profile)
        self.sky_zenith, self.sky_nadir = jnp.asarray(zenith), jnp.asarray(nadir)
        self.shifts = None if colors is None else self._color_tables(model, colors, textures, tex_of_geom)
        # Reflective materials (the DMC floor) mirror the dark scene; dim them by (1 - reflectance).
        reflect = np.zeros(model.ngeom + model.nsite, np.float32)
        for i in range(model.ngeom):
            if model.geom_matid[i] >= 0:
                reflect[i] = model.mat_reflectance[model.geom_matid[i]]
        self.geom_dim = jnp.asarray(1.0 - reflect)

        # Lights and the headlight.
        self.light_body = np.asarray(model.light_bodyid, np.int32)
        self.light_mode = np.asarray(model.light_mode, np.int32)
        self.light_pos = jnp.asarray(model.light_pos, jnp.float32)
        self.light_dir = jnp.asarray(model.light_dir, jnp.float32)
        self.light_poscom0 = jnp.asarray(model.light_poscom0, jnp.float32)
        self.light_pos0 = jnp.asarray(model.light_pos0, jnp.float32)
        if hasattr(model, "light_type"):
            directional = np.asarray(model.light_type) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        else:  # older MuJoCo
            directional = np.asarray(model.light_directional, bool)
        self.light_directional = jnp.asarray(directional)
        self.light_diffuse = jnp.asarray(model.light_diffuse, jnp.float32)
        self.light_ambient = jnp.asarray(model.light_ambient, jnp.float32)
        self.light_active = jnp.asarray(model.light_active, bool)
        self.light_cos_cutoff = jnp.asarray(np.cos(np.deg2rad(model.light_cutoff)), jnp.float32)
        self.light_exponent = jnp.asarray(model.light_exponent, jnp.float32)
        head = model.vis.headlight
        self.head_ambient = jnp.asarray(head.ambient, jnp.float32) * float(bool(head.active))
        self.head_diffuse = jnp.asarray(head.diffuse, jnp.float32) * float(bool(head.active))
        self.tan_half_fovy = float(np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2))

    def _color_tables(self, model, probe, textures, tex_of_geom) -> dict:
        """What a colour setting changes, as arrays: the `self` objects, the grid's texel roles
        (padded to the texture table), the skybox's rgb1 weights read as `_sky` reads its colours."""
        self_mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "self")
        is_self = ([self_mat >= 0 and model.geom_matid[i] == self_mat
                    and _material_colours(model.geom_rgba[i], self_mat) for i in range(model.ngeom)]
                   + [self_mat >= 0 and model.site_matid[i] == self_mat
                      and _material_colours(model.site_rgba[i], self_mat) for i in range(model.nsite)])
        grid_tex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "grid")
        grid_k = textures.index(grid_tex) if grid_tex in textures else -1
        roles = np.zeros(self.tex_table.shape[1:3], np.int32)
        if grid_k >= 0 and probe.grid_roles is not None:
            roles[:probe.grid_roles.shape[0], :probe.grid_roles.shape[1]] = probe.grid_roles
        w_profile, w_zenith, w_nadir = np.zeros(self.sky_profile.shape[0], np.float32), 0.0, 0.0
        if probe.sky_weight is not None and probe.sky_weight.shape[0] == 6 * probe.sky_weight.shape[1]:
            face = probe.sky_weight.shape[1]
            faces = probe.sky_weight.reshape(6, face, face)
            w_profile, c = np.median(faces[0], axis=1), face // 2
            w_zenith, w_nadir = faces[2, c, c], faces[3, c, c]
        return dict(is_self=jnp.asarray(np.asarray(is_self, bool)), grid_k=int(grid_k), grid_roles=jnp.asarray(roles),
                    grid_mark=jnp.asarray(probe.grid_mark), sky_w_profile=jnp.asarray(w_profile, jnp.float32),
                    sky_w_zenith=jnp.float32(w_zenith), sky_w_nadir=jnp.float32(w_nadir),
                    default=jnp.asarray(probe.default, jnp.float32))

    # ---------------------------------------------------------------- camera rays
    def rays(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """World-frame ray origins (3,) and unit directions (H*W, 3), row-major from the top."""
        pos = data.cam_xpos[self.camera_id]
        mat = data.cam_xmat[self.camera_id].reshape(3, 3)
        aspect = self.width / self.height
        jj = (jnp.arange(self.width) + 0.5) / self.width * 2 - 1
        ii = 1 - (jnp.arange(self.height) + 0.5) / self.height * 2
        x = jnp.broadcast_to(jj[None, :] * self.tan_half_fovy * aspect, (self.height, self.width))
        y = jnp.broadcast_to(ii[:, None] * self.tan_half_fovy, (self.height, self.width))
        local = jnp.stack([x, y, -jnp.ones_like(x)], -1).reshape(-1, 3)
        direction = local @ mat.T  # camera axes are the columns of cam_xmat
        return pos, direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)

    # ---------------------------------------------------------------- ray casting
    def cast(self, data) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Nearest hit per pixel: distance (P,), object id (geom id, ngeom + site id) or -1 (P,),
        world normal (P,3), rays (P,3)."""
        origin, direction = self.rays(data)
        n_pix = direction.shape[0]
        best_t = jnp.full((n_pix,), _BIG)
        best_id = jnp.full((n_pix,), -1, jnp.int32)
        best_n = jnp.zeros((n_pix, 3))
        for group in self.groups:
            ids = group.ids
            xpos, xmat = (data.site_xpos, data.site_xmat) if group.site else (data.geom_xpos, data.geom_xmat)
            pos = xpos[ids]                                 # (G, 3)
            mat = xmat[ids].reshape(-1, 3, 3)               # (G, 3, 3)
            # World -> local: v_local = R^T v.
            o_local = jnp.einsum("gji,gj->gi", mat, origin[None] - pos)             # (G, 3)
            d_local = jnp.einsum("gji,pj->pgi", mat, direction)                     # (P, G, 3)
            o_local = jnp.broadcast_to(o_local[None], d_local.shape)
            size = jnp.broadcast_to(self.object_size[group.objects][None], d_local.shape)
            t, n_local = _INTERSECT[group.geom_type](o_local, d_local, size)        # (P, G)
            n_world = jnp.einsum("gij,pgj->pgi", mat, n_local)
            k = jnp.argmin(t, axis=1)
            t_k = jnp.take_along_axis(t, k[:, None], 1)[:, 0]
            n_k = jnp.take_along_axis(n_world, k[:, None, None], 1)[:, 0]
            closer = t_k < best_t
            best_t = jnp.where(closer, t_k, best_t)
            best_id = jnp.where(closer, jnp.asarray(group.objects)[k], best_id)
            best_n = jnp.where(closer[:, None], n_k, best_n)
        best_id = jnp.where(best_t < _BIG, best_id, -1)
        return best_t, best_id, best_n, direction

    def segmentation(self, data) -> jnp.ndarray:
        """Geom id per pixel, -1 for the sky/background: int32 (H, W)."""
        _, ids, _, _ = self.cast(data)
        return jnp.where(ids < self.ngeom, ids, -1).reshape(self.height, self.width)

    # ---------------------------------------------------------------- shading
    def _light_frames(self, data) -> tuple[jnp.ndarray, jnp.ndarray]:
        body = self.light_body
        xpos, xmat = data.xpos[body], data.xmat[body].reshape(-1, 3, 3)
        pos = xpos + jnp.einsum("lij,lj->li", xmat, self.light_pos)
        direction = jnp.einsum("lij,lj->li", xmat, self.light_dir)
        # TRACK / TRACKCOM lights keep their initial orientation and follow the body / subtree COM.
        track = self.light_mode == int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK)
        trackcom = self.light_mode == int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
        pos = jnp.where(track[:, None], xpos + self.light_pos0, pos)
        pos = jnp.where(trackcom[:, None], data.subtree_com[body] + self.light_poscom0, pos)
        direction = jnp.where((track | trackcom)[:, None], self.light_dir, direction)
        return pos, direction / jnp.maximum(jnp.linalg.norm(direction, axis=-1, keepdims=True), _EPS)

    def rgb(self, data, setting=None) -> jnp.ndarray:
        """The camera image: uint8 (H, W, 3); under a colour `setting` ((4, 3): grid_rgb1, grid_rgb2,
        self_rgb, skybox_rgb; needs a renderer built with `colors`) where one is given."""
        if setting is not None and self.shifts is None:
            raise ValueError("this renderer was built without colors=ColorProbe: it cannot apply a colour setting")
        t, ids, normal, direction = self.cast(data)
        hit = ids >= 0
        safe_ids = jnp.maximum(ids, 0)
        origin = data.cam_xpos[self.camera_id]
        point = origin + t[:, None] * direction
        normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), _EPS)
        # Two-sided lighting, as MuJoCo's renderer: face the normal towards the camera.
        normal = jnp.where(jnp.sum(normal * direction, -1, keepdims=True) > 0, -normal, normal)

        geom_rgb = self.geom_rgb
        if setting is not None:
            geom_rgb = jnp.where(self.shifts["is_self"][:, None], setting[2], geom_rgb)
        base = geom_rgb[safe_ids]
        base = jnp.where((self.geom_tex[safe_ids] >= 0)[:, None], self._texture(data, safe_ids, point, setting), base)

        light_pos, light_dir = self._light_frames(data)
        to_light = jnp.where(self.light_directional[None, :, None], -light_dir[None],
                             light_pos[None] - point[:, None])  # (P, L, 3)
        to_light = to_light / jnp.maximum(jnp.linalg.norm(to_light, axis=-1, keepdims=True), _EPS)
        lambert = jnp.maximum(jnp.einsum("pli,pi->pl", to_light, normal), 0.0) * self.light_active
        # Spot lights: OpenGL's cone (cutoff angle) and fall-off exponent.
        cos_angle = jnp.einsum("pli,li->pl", -to_light, light_dir)
        spot = jnp.where(cos_angle >= self.light_cos_cutoff,
                         jnp.maximum(cos_angle, 0.0) ** self.light_exponent, 0.0)
        lambert = lambert * jnp.where(self.light_directional, 1.0, spot)
        diffuse = lambert @ self.light_diffuse                                    # (P, 3)
        head = jnp.maximum(-jnp.sum(normal * direction, -1, keepdims=True), 0.0) * self.head_diffuse
        ambient = self.head_ambient + jnp.sum(self.light_ambient * self.light_active[:, None], 0)
        lit = base * (ambient + diffuse + head) * self.geom_dim[safe_ids][:, None]

        sky = self._sky(direction, setting)
        colour = jnp.where(hit[:, None], lit, sky)
        image = jnp.clip(jnp.round(colour * 255.0), 0, 255).astype(jnp.uint8)
        return image.reshape(self.height, self.width, 3)

    def _sky(self, direction, setting=None) -> jnp.ndarray:
        """Skybox colour along each ray: side-face profile by elevation, up/down faces beyond 45 deg.
        Under a setting, each texel moves by its rgb1 weight times the change of rgb1 (DMC-GB keeps rgb2)."""
        profile, zenith, nadir = self.sky_profile, self.sky_zenith, self.sky_nadir
        if setting is not None:
            change = setting[3] - self.shifts["default"][3]
            profile = profile + self.shifts["sky_w_profile"][:, None] * change
            zenith = zenith + self.shifts["sky_w_zenith"] * change
            nadir = nadir + self.shifts["sky_w_nadir"] * change
        horizontal = jnp.maximum(jnp.linalg.norm(direction[:, :2], axis=-1), _EPS)
        slope = direction[:, 2] / horizontal          # tan(elevation): height on a side face
        rows = profile.shape[0]
        row = jnp.clip(((1 - jnp.clip(slope, -1, 1)) / 2 * (rows - 1)).astype(jnp.int32), 0, rows - 1)
        side = profile[row]
        # On the up/down faces, blend from the face edge to its centre as the ray steepens.
        steep = jnp.clip(1 - 1 / jnp.maximum(jnp.abs(slope), 1.0), 0, 1)[:, None]
        pole = jnp.where((slope > 0)[:, None], zenith, nadir)
        return jnp.where((jnp.abs(slope) > 1)[:, None], (1 - steep) * side + steep * pole, side)

    def _texture(self, data, ids, point, setting=None) -> jnp.ndarray:
        """Colour of 2D-textured geoms at the hit points (planes: local xy coordinates); under a
        setting, the grid's texels are its rgb1 / rgb2 / the mark colour by role, in MuJoCo's bytes."""
        geoms = jnp.minimum(ids, self.ngeom - 1)  # sites are never textured; keep their lookups in range
        pos = data.geom_xpos[geoms]
        mat = data.geom_xmat[geoms].reshape(-1, 3, 3)
        local = jnp.einsum("pji,pj->pi", mat, point - pos)
        uv = local[:, :2] * self.geom_texrepeat[ids]
        uv = uv - jnp.floor(uv)
        tex = jnp.maximum(self.geom_tex[ids], 0)
        hw = self.tex_shape[tex]
        col = jnp.clip((uv[:, 0] * hw[:, 1]).astype(jnp.int32), 0, hw[:, 1] - 1)
        row = jnp.clip(((1 - uv[:, 1]) * hw[:, 0]).astype(jnp.int32), 0, hw[:, 0] - 1)
        texel = self.tex_table[tex, row, col]
        if setting is None or self.shifts["grid_k"] < 0:
            return texel
        checker = jnp.stack([setting[0], setting[1], self.shifts["grid_mark"]])     # by role
        shifted = jnp.floor(checker[self.shifts["grid_roles"][row, col]] * 255.0) / 255.0
        return jnp.where((tex == self.shifts["grid_k"])[:, None], shifted, texel)
