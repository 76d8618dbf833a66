"""``facesynth bake``: the command — its config schema and `run`, which bakes every (shape,
pose) of a config into tables, previews, an index and the assembled meshes."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

from .. import __version__
from ..config import Field, config_hash, within
from ..errors import ConfigError
from ..tables import LookupTable, table_name
from .borrow import TEXTURES
from .head import BELT_RADIUS, HAIR
from .mesh import write_ply
from .previews import contact_sheet, preview_image
from .scene import bake_view, scene_from_shape
from .views import DEFAULT_CENTER, ViewSpec

DEFAULT_POSES = [[0, 0, 0], [22, 0, 0], [40, 0, 0], [55, 0, 0], [75, 0, 0]]


def _check_size(v) -> str | None:
    ints = isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
    if not (ints and len(v) == 2 and all(8 <= x <= 4096 for x in v)):
        return "expected [height, width], two integers in 8..4096"
    return None


def _check_point(n: int, what: str):
    def check(v) -> str | None:
        if v is None:
            return None
        numbers = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not (numbers and len(v) == n):
            return f"expected {what}"
        return None
    return check


def parse_poses(poses) -> list[tuple[float, float, float]]:
    """Target poses from config: each ``[yaw, pitch, roll]`` (pitch, roll optional), a bare
    yaw number, or a mapping ``{yaw:, pitch:, roll:}``; degrees. Raises ConfigError."""
    if not isinstance(poses, list) or not poses:
        raise ConfigError("bake.poses: expected a non-empty list of [yaw, pitch, roll]")
    out = []
    for p in poses:
        if isinstance(p, dict):
            unknown = set(p) - {"yaw", "pitch", "roll"}
            if unknown:
                raise ConfigError(f"bake.poses: unknown key(s) {sorted(unknown)} in {p!r}")
            vals = [p.get("yaw", 0), p.get("pitch", 0), p.get("roll", 0)]
        elif isinstance(p, (int, float)) and not isinstance(p, bool):
            vals = [p, 0, 0]
        elif isinstance(p, list) and 1 <= len(p) <= 3:
            vals = list(p) + [0] * (3 - len(p))
        else:
            raise ConfigError(f"bake.poses: {p!r} is not [yaw, pitch, roll]")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"bake.poses: angles must be numbers, got {p!r}")
        if not (-90 <= vals[0] <= 90 and -60 <= vals[1] <= 60 and -90 <= vals[2] <= 90):
            raise ConfigError(f"bake.poses: {p!r} outside yaw [-90, 90], pitch [-60, 60], roll [-90, 90]")
        out.append(tuple(float(v) for v in vals))
    names = [table_name(0, *v) for v in out]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConfigError(f"bake.poses: duplicate pose(s) {sorted(dup)}")
    return out


def _check_poses(v) -> str | None:
    try:
        parse_poses(v)
    except ConfigError as e:
        return str(e).split(": ", 1)[-1]
    return None


SCHEMA = {
    "io": {
        "out": Field(None, str, "output folder for the tables, previews, index.json and contact sheet", required=True),
    },
    "bake": {
        "shapes": Field(10, int, "number of generic SFM shapes: the mean + shapes-1 deterministic samples",
                        check=within(1, 200)),
        "spread": Field(0.5, float, "spread of the sampled shapes, in standard deviations of each PCA component "
                        "(measured default: closer identity than 1.0 at every yaw, see docs/benchmarks.md)",
                        check=within(0, 3)),
        "components": Field(10, int, "PCA components varied when sampling shapes (the SFM has 63)",
                            check=within(1, 63)),
        "seed": Field(0, int, "random seed of the shape samples (same seed = same shapes everywhere)"),
        "context": Field("head+background", str, "'head+background': face stitched into a generic head, a back "
                         "plane through the head (and a side plane on views turned 60 deg or more); 'face': the "
                         "face alone on an empty background",
                         choices=("head+background", "face")),
        "ears": Field(False, bool, "give the generic head ears (off: the hair volume covers where they are; "
                      "ears sampled from hair or cheek show as dark ovals on turned views)"),
        "head_side": Field(1.0, float, "weight (0..1) of the frontal view's band between the head's outline and "
                           "the face, laid over the side of the head behind a turned face (bake.head_side_texture; "
                           "0: the true points, which a frontal photo sees edge-on: a horizontal smear of hair "
                           "and skull)",
                           check=within(0, 1)),
        "head_side_from": Field(35.0, float, "views turned at least this far (degrees) get bake.head_side (measured: "
                                "more faces found at 40, 55 and 75 deg with the temple texture, identity unchanged; "
                                "see docs/benchmarks.md)", check=within(0, 90)),
        "head_side_texture": Field("temple", str, "how bake.head_side lays the frontal band on: 'temple' lays "
                                   "each row's band once at the face, then repeats the band of the temple rows (hair "
                                   "or skin; no ear, earring or collar repeated down the side of the head); 'mirror' "
                                   "repeats each row's own band from the face outward at the photo's own scale, "
                                   "mirrored at each end; 'stretch' spreads it once, 2-8x wider (horizontal streaks)",
                                   choices=TEXTURES),
        "hair": Field(HAIR, float, "mm of hair volume the generic head adds around the skull, so that the "
                      "photo's hair lands on the head (0: a bald skull)",
                      check=within(0, 40, "mm")),
        "belt": Field(BELT_RADIUS, float, "radius r (mm) of the soft blending belt between face and head (paper: 2 cm)",
                      check=within(1, 60, "mm")),
        "size": Field([224, 224], list, "output image size [height, width] in pixels", check=_check_size),
        "focal": Field(750.0, float, "target focal length in pixels",
                       check=lambda v: None if v > 0 else "must be positive"),
        "principal_point": Field(None, list, "target principal point [cx, cy] in pixels; null = image centre",
                                 nullable=True, check=_check_point(2, "[cx, cy]")),
        "distance": Field(1000.0, float, "camera distance (mm) from the orbit centre; the face scale is "
                          "focal/distance pixels per mm", check=lambda v: None if v > 300 else "must exceed 300 mm"),
        "center": Field(list(DEFAULT_CENTER), list, "model point [x, y, z] (mm) every view orbits and centres "
                        "(default: centroid of the SFM mean's inner-face landmarks)",
                        check=_check_point(3, "[x, y, z]")),
        "poses": Field(DEFAULT_POSES, list, "target poses [yaw, pitch, roll] in degrees (yaw > 0: the face turns "
                       "towards the image's right)", check=_check_poses),
        "mesh": Field(None, str, "a generic shape of your own instead of the SFM: PLY/OBJ face (or head) mesh in "
                      "the model frame (mm, y up, face towards +z)", nullable=True),
        "landmarks": Field(None, str, "landmark index file of bake.mesh: eos TOML mapping or 68 vertex indices "
                           "(-1 = none)", nullable=True),
        "previews": Field(True, bool, "write previews/<table>.png and contact_sheet.png"),
        "meshes_dir": Field(None, str, "where the assembled meshes go as PLY; null = "
                            "$FACESYNTH_CACHE/heads/<config hash>", nullable=True),
    },
}

# keys that change outputs other than the tables: they do not invalidate baked tables
_NOT_HASHED = ("previews", "meshes_dir")


# bumped when the same config bakes different geometry, so that existing tables are rebaked
GEOMETRY_VERSION = 9  # 2: the back plane through the head, hair volume, side plane from 60 deg; 3: face/head
# labels by majority (`scene.tidy_face_region`: no speckled boundary where the face lies on the head);
# 4: tables keep the true points of the borrowed side of the head (`LookupTable.side_points`);
# 5: and the jaw rows' skin alternative (`LookupTable.side_skin_points`); 6: and the temples' reach
# (`LookupTable.side_reach_points`, `side_probe`); 7: the temple rows' repeats leave out the skin next to the
# face (`borrow.TEMPLE_OUTER_FROM`); 8: no jaw row takes the band of the face's first rows
# (`borrow.TEMPLE_TOP_WIDTH`: a line of forehead across the side of the head); 9: and the crown's draw-in
# (`LookupTable.crown_index` .. `crown_probe`)
# (bake.head_side is hashed as an option: its default's tables differ from version 2's)


def bake_config_hash(bake_cfg: dict) -> str:
    """Hash of everything that determines the tables' content."""
    cfg = {k: v for k, v in bake_cfg.items() if k not in _NOT_HASHED}
    if cfg.get("head_side") == 0.0:  # the geometry before the option existed: the same hash
        del cfg["head_side"]
        cfg.pop("head_side_from", None)
        cfg.pop("head_side_texture", None)
    return config_hash({**cfg, "geometry": GEOMETRY_VERSION})


def _existing_meta(path: Path) -> dict | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))
    except Exception:  # missing, truncated or foreign file: bake it again
        return None


def _generic_shapes(bc: dict) -> list:
    from .. import model

    if bc["mesh"]:
        if not bc["landmarks"]:
            raise ConfigError("bake.landmarks is required with bake.mesh (68 landmark vertex indices)")
        return [model.load_mesh_shape(bc["mesh"], bc["landmarks"], index=0)]
    if bc["landmarks"]:
        raise ConfigError("bake.landmarks is only used with bake.mesh")
    return model.sfm_shapes(bc["shapes"], bc["spread"], bc["components"], bc["seed"])


def view_from_config(bc: dict) -> ViewSpec:
    """ViewSpec of a bake config section."""
    pp = bc.get("principal_point")
    return ViewSpec(size=(int(bc["size"][0]), int(bc["size"][1])), focal=float(bc["focal"]),
                    principal_point=None if pp is None else (float(pp[0]), float(pp[1])),
                    distance=float(bc["distance"]), center=tuple(float(x) for x in bc["center"]))


def run(cfg: dict, progress: bool = True) -> dict:
    """Bake every (shape, pose) of the config into ``cfg["io"]["out"]``.

    Writes ``<table>.npz`` (see `tables.LookupTable`), ``index.json``, ``previews/<table>.png``
    and ``contact_sheet.png``; the assembled meshes go to ``bake.meshes_dir`` as PLY. A table
    whose file already holds the same config hash, model sha256 and facesynth version is kept
    (unless ``run.overwrite``).

    Returns a summary: tables, baked, skipped, seconds, out, index, contact_sheet, meshes.
    """
    from tqdm import tqdm

    from ..io import atomic_write_bytes, atomic_write_text
    from ..model import cache_dir

    t0 = time.perf_counter()
    bc = cfg["bake"]
    out = Path(cfg["io"]["out"])
    poses = parse_poses(bc["poses"])
    view = view_from_config(bc)
    chash = bake_config_hash(bc)
    overwrite = bool(cfg.get("run", {}).get("overwrite"))  # --overwrite: bake every table again
    shapes = _generic_shapes(bc)
    meshes_dir = Path(bc["meshes_dir"]) if bc.get("meshes_dir") else cache_dir() / "heads" / chash
    out.mkdir(parents=True, exist_ok=True)

    entries, previews, labels = [], {}, {}
    baked = skipped = 0
    bar = tqdm(total=len(shapes) * len(poses), desc="bake", unit="view", disable=not progress)
    for row, shape in enumerate(shapes):
        names = [table_name(shape.index, *p) for p in poses]
        paths = [out / f"{n}.npz" for n in names]
        metas = [_existing_meta(p) for p in paths]
        same = [m is not None and m.get("config_hash") == chash and m.get("model_sha256") == shape.source
                and m.get("facesynth_version") == __version__ and not overwrite for m in metas]
        scene = None
        ply = meshes_dir / f"shape{shape.index:02d}.ply"
        if not all(same) or not ply.exists():
            scene, asm = scene_from_shape(shape, context=bc["context"], ears=bc["ears"], belt_radius=bc["belt"],
                                          hair=bc["hair"], head_side=bc["head_side"],
                                          head_side_from=bc["head_side_from"],
                                          head_side_texture=bc["head_side_texture"])
            scene.meta.update(config_hash=chash, shape_coefficients=shape.extra.get("coefficients"))
            write_ply(ply, asm.mesh, asm.tri_region)
        for col, (pose, name, path, ok) in enumerate(zip(poses, names, paths, same)):
            png = out / "previews" / f"{name}.png"
            if ok:
                skipped += 1
                table = LookupTable.load(path) if bc["previews"] else None
            else:
                table = bake_view(scene, *pose, view=view)
                table.save(path)
                baked += 1
            if bc["previews"]:
                img = preview_image(table)
                if not ok or not png.exists():
                    atomic_write_bytes(png, cv2.imencode(".png", img)[1].tobytes())
                previews[(row, col)] = img
                labels[(row, col)] = name
            entries.append({"file": path.name, "shape_index": shape.index, "yaw": pose[0], "pitch": pose[1],
                            "roll": pose[2], "preview": f"previews/{name}.png" if bc["previews"] else None})
            bar.update(1)
    bar.close()
    sheet = None
    if bc["previews"] and previews:
        sheet = atomic_write_bytes(out / "contact_sheet.png",
                                   cv2.imencode(".png", contact_sheet(previews, labels))[1].tobytes())
    index = {"tables": entries, "config_hash": chash, "model_sha256": sorted({s.source for s in shapes}),
             "facesynth_version": __version__, "size": list(view.size), "context": bc["context"],
             "poses": [list(p) for p in poses], "shapes": [{"index": s.index, "name": s.name} for s in shapes],
             "meshes": str(meshes_dir), "conventions": "see facesynth/bake/views.py: yaw > 0 turns the face towards the "
             "image's right; R = diag(1,-1,-1) Rz(roll) Rx(pitch) Ry(yaw)"}
    atomic_write_text(out / "index.json", json.dumps(index, indent=1))
    return {"tables": len(entries), "baked": baked, "skipped": skipped,
            "seconds": round(time.perf_counter() - t0, 2), "out": str(out), "index": str(out / "index.json"),
            "contact_sheet": str(sheet) if sheet else None, "meshes": str(meshes_dir)}
