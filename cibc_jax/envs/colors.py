"""DMC-GB's colour shifts: the settings, their checks, and how a model's colours depend on them.

A setting is DMC-GB's dict (Hansen & Wang 2021, `src/env/wrappers.py` and its edited
`suite/common/settings.py`): `grid_rgb1`, `grid_rgb2` (the floor's checker texture), `self_rgb`
(material `self`, the agent's body, alpha 1) and `skybox_rgb` (the skybox gradient's upper colour),
RGB in [0, 1]. DMC-GB writes them into dm_control's `common/materials.xml` and `skybox.xml` and
recompiles the model. Here a setting is four RGB rows, a (4, 3) float32 array in `FIELDS` order,
and the renderer applies it to the compiled model's colours (`ColorProbe`), so one program serves
every setting. `palette(spec)` turns a user's spec (None, 'easy', 'hard', 'default', a list of
settings or names) into the (K, 4, 3) table an env draws one row of per episode.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import xml.etree.ElementTree as ET
from typing import Callable, Sequence

import mujoco
import numpy as np

FIELDS = ("grid_rgb1", "grid_rgb2", "self_rgb", "skybox_rgb")
NAMES = ("easy", "hard")         # DMC-GB's two sets, 100 settings each (data/dmcgb/)
DEFAULT = "default"              # the model's own colours, as one setting
MATERIALS, SKYBOX = "./common/materials.xml", "./common/skybox.xml"
_DATA = os.path.join(os.path.dirname(__file__), "data", "dmcgb")


class ColorError(ValueError):
    """A colour spec that is not a known name or a valid setting (one line, for the CLI)."""


@functools.lru_cache(maxsize=None)
def named(name: str) -> np.ndarray:
    """DMC-GB's `color_<name>` settings as a (100, 4, 3) float32 array."""
    if name not in NAMES:
        raise ColorError(f"unknown colour set {name!r}; expected one of {', '.join(NAMES)}")
    with open(os.path.join(_DATA, f"color_{name}.json")) as f:
        settings = json.load(f)
    return np.stack([as_rows(s, f"color_{name}[{i}]") for i, s in enumerate(settings)])


def as_rows(setting, where: str = "the colour setting") -> np.ndarray:
    """One setting dict as (4, 3) float32 rows in FIELDS order; ColorError if a key is missing or a
    value is not three numbers in [0, 1]."""
    if not isinstance(setting, dict):
        raise ColorError(f"{where} is {setting!r}; expected 'easy', 'hard', '{DEFAULT}' or a dict with "
                         f"{', '.join(FIELDS)}")
    missing = [k for k in FIELDS if k not in setting]
    if missing:
        raise ColorError(f"{where} lacks {', '.join(missing)} (a setting has {', '.join(FIELDS)})")
    unknown = sorted(set(setting) - set(FIELDS))
    if unknown:
        raise ColorError(f"{where} has unknown keys {', '.join(unknown)} (a setting has {', '.join(FIELDS)})")
    rows = []
    for k in FIELDS:
        try:
            value = np.asarray(setting[k], np.float64)
        except (TypeError, ValueError):
            value = None
        if value is None or value.shape != (3,) or not np.all(np.isfinite(value)):
            raise ColorError(f"{where}'s {k} is {setting[k]!r}; expected three numbers in [0, 1]")
        if np.any(value < 0) or np.any(value > 1):
            raise ColorError(f"{where}'s {k} {value.tolist()} is outside [0, 1]")
        rows.append(value)
    return np.asarray(rows, np.float32)


def parts(spec) -> list[tuple[str, object]]:
    """A spec as its named parts: [(label, 'easy' | 'hard' | 'default' | a setting dict), ...]."""
    if spec is None:
        return []
    if isinstance(spec, str):
        spec = [spec]
    if isinstance(spec, dict) or not isinstance(spec, Sequence):
        raise ColorError(f"colors must be None, a name ({', '.join(NAMES)}, {DEFAULT}) or a list of "
                         f"names and settings; got {spec!r}")
    out = []
    for i, item in enumerate(spec):
        if isinstance(item, str):
            if item != DEFAULT and item not in NAMES:
                raise ColorError(f"unknown colour set {item!r}; expected one of {', '.join(NAMES)}, {DEFAULT} "
                                 "or a setting dict")
            out.append((item, item))
        else:
            as_rows(item, f"colour setting {i}")
            out.append((f"setting {i}", item))
    if not out:
        raise ColorError("colors is an empty list; pass None for the default colours")
    return out


def palette(spec, default: np.ndarray) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    """The (K, 4, 3) settings of `spec` (None: no palette, K = 0) and each named part's rows
    (start, count). `default` is the model's own setting (`ColorProbe.default`), for 'default'."""
    rows, ranges = [], {}
    for label, item in parts(spec):
        block = (default[None] if item == DEFAULT else named(item) if isinstance(item, str)
                 else as_rows(item)[None])
        ranges.setdefault(label, (sum(len(r) for r in rows), len(block)))
        rows.append(block)
    if not rows:
        return np.zeros((0, 4, 3), np.float32), {}
    return np.concatenate(rows).astype(np.float32), ranges


# --------------------------------------------------------------------------------------
# DMC-GB's edit of dm_control's common assets, and what it changes in a compiled model.
# --------------------------------------------------------------------------------------

def _rgb_text(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def edit_assets(assets: dict, setting: np.ndarray | None = None, *, grid: dict | None = None,
                self_rgba=None, skybox: dict | None = None) -> dict:
    """A copy of dm_control's assets with DMC-GB's edit of `setting` (a dict, or (4, 3) rows) applied to
    materials.xml and skybox.xml, or with the given attributes of the `grid` texture, the `self`
    material's rgba and the `skybox` texture (what `probe` compiles)."""
    grid, skybox = dict(grid or {}), dict(skybox or {})
    if isinstance(setting, dict):   # its own (float64) values, as DMC-GB writes them
        as_rows(setting)
        setting = [setting[k] for k in FIELDS]
    if setting is not None:
        setting = np.asarray(setting, np.float64)
        grid.update(rgb1=_rgb_text(setting[0]), rgb2=_rgb_text(setting[1]))
        self_rgba = [*setting[2], 1.0]
        skybox.update(rgb1=_rgb_text(setting[3]))
    out = dict(assets)
    materials = ET.fromstring(assets[MATERIALS])
    for tex in materials.iter("texture"):
        if tex.get("name") == "grid":
            for k, v in grid.items():
                tex.set(k, v)
    for mat in materials.iter("material"):
        if mat.get("name") == "self" and self_rgba is not None:
            mat.set("rgba", _rgb_text(self_rgba))
    out[MATERIALS] = ET.tostring(materials)
    sky = ET.fromstring(assets[SKYBOX])
    for tex in sky.iter("texture"):
        if tex.get("name") == "skybox":
            for k, v in skybox.items():
                tex.set(k, v)
    out[SKYBOX] = ET.tostring(sky)
    return out


def default_setting(assets: dict) -> np.ndarray:
    """dm_control's own colours as a setting ((4, 3) float32), read from its asset files."""
    def rgb(root, tag, name, attr):
        for el in ET.fromstring(root).iter(tag):
            if el.get("name") == name:
                return [float(x) for x in el.get(attr).split()[:3]]
        raise ColorError(f"dm_control's assets have no {tag} {name!r}")
    return np.asarray([rgb(assets[MATERIALS], "texture", "grid", "rgb1"),
                       rgb(assets[MATERIALS], "texture", "grid", "rgb2"),
                       rgb(assets[MATERIALS], "material", "self", "rgba"),
                       rgb(assets[SKYBOX], "texture", "skybox", "rgb1")], np.float32)


def texture_pixels(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    """The named texture's uint8 pixels (H, W, 3), or None where the model has none of that name."""
    from cibc_jax.envs.render import texture_bytes
    t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, name)
    return None if t < 0 else texture_bytes(model, t)


@dataclasses.dataclass(frozen=True)
class ColorProbe:
    """How a compiled model's colours follow a setting (static; `Renderer` reads it).

    grid_roles: which of (rgb1, rgb2, mark) each texel of the `grid` texture is, int32 (H, W)
    (None where the model has no floor texture); grid_mark: its mark colour, which DMC-GB keeps;
    sky_weight: the weight of the skybox's rgb1 in each texel of its gradient (MuJoCo's own
    gradient, read from a model compiled with rgb1 = white, rgb2 = black, no marks), float32
    (6 H, W) as the skybox texture is laid out; default: the model's own setting (4, 3).
    """
    grid_roles: np.ndarray | None
    grid_mark: np.ndarray
    sky_weight: np.ndarray | None
    default: np.ndarray


def probe(load_model: Callable[[Callable[[dict], dict] | None], mujoco.MjModel], assets: dict) -> ColorProbe:
    """Compile the model once with probe colours and read which texel follows which colour.
    `load_model(edit)` compiles the task's model with `edit` applied to dm_control's assets."""
    default = default_setting(assets)
    grid_edit = dict(rgb1="1 0 0", rgb2="0 1 0", markrgb="0 0 1")
    sky_edit = dict(rgb1="1 1 1", rgb2="0 0 0", mark="none")
    model = load_model(lambda a: edit_assets(a, grid=grid_edit, skybox=sky_edit))
    grid = texture_pixels(model, "grid")
    roles = None if grid is None else np.argmax(grid, axis=-1).astype(np.int32)
    mark = ET.fromstring(assets[MATERIALS]).find(".//texture[@name='grid']").get("markrgb", "0 0 0")
    sky = texture_pixels(model, "skybox")
    weight = None if sky is None else (sky[..., 0].astype(np.float32) / 255.0)
    return ColorProbe(roles, np.asarray([float(x) for x in mark.split()], np.float32), weight, default)
