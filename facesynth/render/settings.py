"""The ``render`` command's settings: its schema (the one place where each setting's default,
type, check and help are written; configs/render.yaml, ``--help`` and the README follow it) and
`RenderSettings`, the typed object generated from it that the render code reads."""

from __future__ import annotations

from ..config import Field, retire, settings_class, within
from ..imageio import IMAGE_SCHEMA
from ..manifest import MANIFEST_FIELDS
from .camera import DEFAULT_FOCAL, DEFAULT_MAX_ERROR
from .beyond_jaw import MODES as BEYOND_JAW_MODES
from .hair_reach import MODES as REACH_MODES
from .frontalize import RIM_VIEW_MAX
from .input_pose import MAX_TURN_BACK
from .jaw_side import MODES as JAW_MODES
from .native import KERNELS
from .prepared import CONTEXTS
from .source import FILLS
from .symmetry import SymmetryParams
from .targets import DEFAULT_NEAR_VIEW, PITCH_CHOICES
from .warp import INTERPOLATIONS


def _check_targets(v) -> str | None:
    if v == "near_view":
        return None
    if not isinstance(v, list) or not v:
        return "expected 'near_view' or a non-empty list of yaws / [yaw, pitch, roll] poses"
    for p in v:
        if isinstance(p, bool):
            return f"bad pose {p!r}"
        if isinstance(p, (int, float)):
            continue
        if not (isinstance(p, list) and 1 <= len(p) <= 3 and all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                                               for a in p)):
            return f"bad pose {p!r}: expected a yaw or [yaw, pitch, roll] in degrees"
    return None


def _check_near_view(v) -> str | None:
    if not isinstance(v, list) or not v:
        return "expected a list of {max_yaw: deg, yaws: all | [deg, ...]} rules"
    for r in v:
        if not isinstance(r, dict) or set(r) != {"max_yaw", "yaws"}:
            return f"bad rule {r!r}: expected exactly the keys max_yaw and yaws"
        if not isinstance(r["max_yaw"], (int, float)) or isinstance(r["max_yaw"], bool):
            return f"bad rule {r!r}: max_yaw must be a number of degrees"
        ys = r["yaws"]
        if ys != "all" and not (isinstance(ys, list) and all(isinstance(y, (int, float)) and not isinstance(y, bool)
                                                               for y in ys)):
            return f"bad rule {r!r}: yaws must be 'all' or a list of degrees"
    return None


def _check_shapes(v) -> str | None:
    if v == "all":
        return None
    if isinstance(v, dict) and len(v) == 1 and set(v) <= {"random", "best"}:
        k = next(iter(v.values()))
        if isinstance(k, int) and not isinstance(k, bool) and k >= 1:
            return None
    return "expected 'all', {random: k} or {best: k} with k >= 1"


def _check_color(v) -> str | None:
    if isinstance(v, list) and len(v) == 3 and all(isinstance(c, (int, float)) and 0 <= c <= 255 for c in v):
        return None
    return "expected [B, G, R] with values in 0..255"


def _pos(v) -> str | None:
    return None if v > 0 else "must be > 0"


def _opt_size(v) -> str | None:
    return None if v is None or 16 <= v <= 4096 else "expected null or 16..4096 pixels"


SCHEMA = {
    "io": {
        **MANIFEST_FIELDS,
        "landmarks": Field(None, str, "landmarks: a `facesynth landmarks` output folder, one of its .npz files, "
                           "or a folder of .pts files (default: only the manifest's landmarks column)",
                           nullable=True),
        "tables": Field(None, str, "folder of baked tables (with index.json) from `facesynth bake`", required=True),
        "out": Field(None, str, "output folder (images or tar shards, index-XXXXX.csv, preview.png, shards/)",
                     required=True),
        "preview": Field(0, int, "write preview.png: a contact sheet (input | aligned | each view) of the first "
                         "N rendered items", check=within(0, 200)),
    },
    **IMAGE_SCHEMA,
    "render": {
        "targets": Field("near_view", (str, list), "target poses: 'near_view' (chosen from the input's |viewing yaw| by "
                         "render.near_view) or a list of baked yaws / [yaw, pitch, roll]", check=_check_targets),
        "near_view": Field([dict(r) for r in DEFAULT_NEAR_VIEW], list,
                           "near_view rules, first match wins: |input viewing yaw| < max_yaw -> yaws ('all' = every "
                           "baked yaw); default as the paper's code: <15 all, 15-40 -> 40,55,75, >40 -> 55,75",
                           check=_check_near_view),
        "tilt_levelled": Field(0.65, float, "share of the photo's head tilt (its pitch as the fit reads it, against "
                               "the view's) the views level: the rest stays in the face's texture on the level head "
                               "(1: all levelled, as in the paper; levelling re-poses the face through the generic "
                               "shape's depth, where it is least like the person)", check=within(0.0, 1.0)),
        "true_side_from": Field(15.0, float, "degrees: a photo whose camera sees the head turned this far or further "
                                "shows the side of its head (ear, hair, the neck behind the jaw), so its views sample "
                                "it on the head's true points there; a photo turned less (it sees that side edge-on) "
                                "gets the side the bake textured from the frontal view's band (bake.head_side)",
                                check=within(0.0, 90.0)),
        "pitch": Field("all", str, "tables baked at several pitches (bake.poses): per target yaw every one (all), "
                       "the one nearest the input's own pitch (nearest: the head turns and keeps its tilt) or the one "
                       "nearest 0 (level: the tilt levelled, as in the paper's tables)", choices=PITCH_CHOICES),
        "shapes": Field({"random": 1}, (str, dict), "generic shapes per target pose: 'all', {random: k} "
                        "(k shapes drawn per item and view, deterministic in key and seed; the paper uses 1), or "
                        "{best: k} (the k shapes whose input camera fits the item's landmarks best, every view)",
                        check=_check_shapes),
        "seed": Field(0, int, "seed of the random shape choice"),
        "context": Field("head+background", str, "'head+background': head, neck and background planes; "
                         "'face': the face region on a constant background", choices=CONTEXTS),
        "background": Field([0, 0, 0], list, "BGR colour of pixels with nothing to show (face context, "
                            "pixels no table ray hit)", check=_check_color),
        "interpolation": Field("cubic", str, "sampling of the input: cubic or linear", choices=tuple(INTERPOLATIONS)),
        "max_input_scale": Field(1.5, float, "a photo that shows the face at more than this many photo pixels per "
                                 "view pixel (where the views look, at the bridge of the nose) is first reduced by area "
                                 "averaging to one photo pixel per view pixel, once for all its views: sampled point by "
                                 "point, a finer photo turns its grain into speckle and the edges of hair and glasses "
                                 "into steps; null: the photo as it is", nullable=True,
                                 check=lambda v: None if v is None or v >= 1.0 else "expected null or >= 1"),
        "kernel": Field("auto", str, "auto = facesynth's C kernels where built: fused cubic sampling (AVX2/FMA or "
                        "AVX-512), pose refinement, soft symmetry, input preparation, occlusion fill, the crown's "
                        "layout; opencv = numpy and OpenCV for all of them (the same views to within one grey "
                        "level)", choices=KERNELS),
        "fill": Field("extend", str, "points outside the input image: extend (its border carried out, smoothed "
                      "along the border more the farther out; nothing mirrored), smooth (mirror fading into a blur: "
                      "shows what the frame cuts twice), reflect, replicate (streaks), constant", choices=FILLS),
        "fill_pad": Field(0.25, float, "extend/smooth/reflect: pad width around the input, fraction of its longer "
                          "side", check=within(0, 2)),
        "fill_fade": Field(0.1, float, "extend/smooth: distance (fraction of the longer side) over which the "
                           "border (extend) or the mirror (smooth) fades into the far field",
                           check=lambda v: None if 0 < v <= 2 else "expected (0, 2]"),
        "fill_value": Field([127, 127, 127], list, "constant fill colour (BGR)", check=_check_color),
        "black_borders": Field(True, bool, "treat near-black regions touching the image border (the empty "
                               "wedges of aligned datasets such as LFW deep-funneled) as outside the photo and "
                               "fill them smoothly from their surroundings"),
        "black_threshold": Field(10, int, "near-black level (all channels <= this) for black_borders",
                                 check=within(0, 64)),
        "symmetry": Field(True, bool, "soft symmetry on frontal targets: self-occluded / foreshortened pixels "
                          "take their mirror's colour (eye regions never)"),
        "symmetry_max_yaw": Field(0.0, float, "soft symmetry for targets with |yaw| <= this (0: frontal only; "
                                  "e.g. 22 to include near-frontal)", check=lambda v: None if v >= 0 else "must be >= 0"),
        "symmetry_lo": Field(0.0, float, "a pixel whose normal makes cos < lo with the direction to the input "
                             "camera is fully replaced by its mirror"),
        "symmetry_hi": Field(0.3, float, "... and cos > hi keeps its own colour (smooth in between)"),
        "symmetry_occlusion": Field(True, bool, "also mirror pixels hidden behind the face in the input view "
                                    "(depth-buffer test), e.g. the far side of the head"),
        "symmetry_occlusion_tol": Field(15.0, float, "mm behind the visible surface before a pixel counts as "
                                        "hidden (fully at twice this)", check=_pos),
        "symmetry_context": Field(True, bool, "frontal views with soft symmetry (or frontalize) of a photo turned "
                                  "more than 5 degrees: the head, the background beside it and the face's rim "
                                  "(not the eyes) on the side away from the photo's camera take their mirror image "
                                  "(the side the photo sees), in full from 10 degrees, over a band beyond the head "
                                  "that widens with the turn: no second head's edge or cheek contour, cut hair or "
                                  "floating ear there; the occlusion fill leaves those views alone"),
        "eye_feather": Field(3.0, float, "pixels over which mirroring fades out towards the eye regions",
                             check=lambda v: None if v >= 0 else "must be >= 0"),
        "destreak": Field(False, bool, "wash out streaks: head and background pixels the photo sees at a grazing "
                          "angle (stretched from a thin strip of it) fade into a blurred copy of the view; "
                          "face pixels are never changed"),
        "destreak_sigma": Field(6.0, float, "destreak, face_stretch_blur and contour_blur: blur width in pixels", check=_pos),
        "face_stretch_blur": Field(None, float, "face pixels the view shows more than this many times wider than "
                                   "the photo does (the cheek towards the ear of a turned view of a frontal photo, "
                                   "stretched from a thin strip of it: streaks) fade into a blurred copy of the view, "
                                   "fully at twice that; null: off", nullable=True, check=within(1.0, 10.0)),
        "stretch_smooth": Field(2.0, float, "views turned 35 degrees or more: face pixels the view shows stretched "
                                "along the row more than this many times as much as down the column (the cheek a "
                                "turned view of a frontal photo reveals, from a few photo px at the face's edge: "
                                "each photo row a horizontal streak) are smoothed across the rows only, among face "
                                "pixels, fully at twice that; null: off", nullable=True, check=within(1.0, 10.0)),
        "contour_blur": Field(None, float, "e.g. 25: views turned 39 degrees or more: background pixels within "
                              "this many px of the head's outline (the generic head's, not the person's; just "
                              "beyond it the photo shows the person's own far cheek, ear or hair: a second ear "
                              "or head edge) fade into a blurred copy of the view (destreak_sigma), fully on the "
                              "nearer half; null: off", nullable=True, check=_pos),
        "jaw_side": Field("auto", str, "the side of the head behind the jaw of a turned view (tables baked with "
                          "bake.head_side_texture temple): auto: the jaw's own skin in its shade where the tables carry "
                          "it (no dark lock behind a short-haired jaw; long hair reads as tucked behind the ear); "
                          "skin: the same, refusing tables without it; match: the hair beside the temples where "
                          "the photo's colour beside the jaw matches it, else the skin (colours often mistake a "
                          "dark collar or wall for hair); hair: the bake's hair always",
                          choices=JAW_MODES),
        "hair_reach": Field("auto", str, "the side of the head of a turned view (tables baked with "
                            "bake.head_side_texture temple): auto: sampled only as far out from the face as the "
                            "photo's hair beside the temples reaches (short hair or a narrow head: no wall "
                            "repeated between the locks), and the crown above the face laid out of the scalp or "
                            "hair the photo shows over it (a bald head: no dome of wall over it; before a wall "
                            "darker than the forehead only a bald scalp's long read counts: dark hair stays); "
                            "full: the band and the crown to the generic head's outline, as baked",
                            choices=REACH_MODES),
        "beyond_jaw": Field("skin", str, "views turned 35 degrees or more, of photos turned less far: the face "
                            "pixels of the revealed cheek whose photo sample lies beyond the person's jaw line (a "
                            "face narrower than the generic one: a wedge of wall, collar or hair inside the cheek) "
                            "take the colour of the jaw's skin just inside the line, in the neck's shade, and so does the "
                            "skin jaw_side lays behind the jaw (skin; the jaw line stays where the person's is); "
                            "photo: the photo as it is there",
                            choices=BEYOND_JAW_MODES),
        "occlusion_fill": Field(True, bool, "head+background views turned 40 degrees or more and less far round than "
                                "the photo (a 75-degree view of a profile the camera sees from 82), and views "
                                "turned less of photos turned at least 15 degrees further round (10 for views "
                                "turned 20 or more; the frontal view of a 30-degree photo, the 22-degree view of a "
                                "35-degree one): background pixels whose photo sample lies behind the head "
                                "or neck (the person's nose, lips, chin, the head's edge: a second profile line, a "
                                "second face or head) sample what the photo shows beyond the head's outline "
                                "instead, mirrored outwards; other views unchanged"),
        "occlusion_grow": Field(0.05, float, "occlusion_fill: the head's silhouette in the photo (the generic head "
                                "and the hull of the landmarks) grows by this fraction of the head's size, for the "
                                "person's outline that the generic head does not match", check=within(0, 0.2)),
        "mirror_back": Field(True, bool, "the views of a mirrored input (flip) are mirrored back: they show the "
                             "person as they are (their own left and right, as in the photo) turned the way the "
                             "photo is turned, at the mirrored pose (yaw and roll negated in the index and the "
                             "view names, e.g. yawm40_s03); false: as the paper's code, every view turned the "
                             "tables' way, which for a mirrored input is the person's mirror image"),
        "flip": Field("auto", str, "auto: mirror inputs that show the other side than the baked tables; never",
                      choices=("auto", "never")),
        "focal": Field(DEFAULT_FOCAL, float, "input focal length K^I as a multiple of the image's longer "
                       "side (measured default, see README)", check=_pos),
        "focal_px": Field(None, float, "input focal length in pixels (overrides focal)", nullable=True,
                          check=lambda v: None if v is None or v > 0 else "must be > 0"),
        "max_pose_error": Field(DEFAULT_MAX_ERROR, float, "fail an item as bad_pose_fit when the mean "
                                "landmark reprojection error exceeds this fraction of the inter-ocular distance",
                                check=_pos),
        "frontalize": Field(False, bool, "inputs with frontalize_min_yaw <= |yaw| < frontalize_max_yaw (the input "
                            "camera's viewing yaw) also get the frontal view, frontalized, e.g. to pool frontalized "
                            "profiles"),
        "frontalize_min_yaw": Field(35.0, float, "the frontal view (a fixed target's or frontalize's) of an input "
                                    "turned this far (degrees) or more is frontalized: the half of the face the photo "
                                    "shows, mirrored onto the other half (far eye included) and the head with it "
                                    "(nearer frontal: soft symmetry); its views turned less than "
                                    f"{RIM_VIEW_MAX:g} degrees take the "
                                    "mirror on the far side's face rim and head only (no wall or next person down "
                                    "the far cheek)", check=within(0, 90)),
        "frontalize_max_yaw": Field(60.0, float, "frontalize: inputs turned this far (degrees) or more get no "
                                    "frontal view: the photo sees the middle of the face edge-on, and the frontal "
                                    "view shows pale stripes of background down the nose and forehead",
                                    check=within(0, 91)),
        "min_pose_confidence": Field(0.0, float, "fail items as unreliable_landmarks whose landmarks' recorded pose "
                                     "confidence is below this (0..1; 0: render all)",
                                     check=within(0, 1)),
        "max_unseen": Field(0.1, float, "a target view (unless soft symmetry fills it) in which more than this "
                            "share of the landmarks it shows are ones the photo does not show (the landmarks' "
                            "per-point visibility) is rendered as unseen_views says: it would need texture the photo "
                            "does not hold, e.g. a 55-degree view of a full profile (a doubled face); such a view "
                            "of a photo turned frontalize_max_yaw or more is not written when it is frontal with "
                            f"soft symmetry over it or turned {MAX_TURN_BACK:g} degrees or more less than the photo (a fixed "
                            "targets list's 0-, 22- and 40-degree views of a profile: a patch of wall over the "
                            "nose and far eye); 1: never",
                            check=within(0, 1)),
        "unseen_views": Field("face", str, "a target view over max_unseen: render the face alone on `background` "
                              "(face; the head and background planes beside a face turned back towards the camera "
                              "would show the photo's face a second time), or skip it (skip)",
                              choices=("skip", "face")),
        "refit_visible": Field(True, bool, "refit the pose with the landmarks visible in the baked view nearest "
                               "the first estimate (drops far-side points of turned faces)"),
        "aligned": Field(True, bool, "also write the in-plane aligned view (similarity transform to a reference "
                         "layout)"),
        "aligned_size": Field(None, int, "side of the aligned view in pixels (null: the output size)",
                              nullable=True, check=_opt_size),
        "aligned_scale": Field(1.0, float, "zoom of the aligned view's reference layout (>1: tighter crop)",
                               check=_pos),
        "size": Field(None, int, "output side in pixels after crop (null: the tables' size, e.g. 224)",
                      nullable=True, check=_opt_size),
        "crop": Field(1.0, float, "keep this central fraction of each rendered view before resizing",
                      check=within(0.1, 1.0)),
        "format": Field("jpg", str, "output image format", choices=("jpg", "png")),
        "quality": Field(95, int, "JPEG quality", check=within(1, 100)),
        "writer": Field("files", str, "files: out/<subject>/<key>__<view>.jpg; tar: WebDataset-style tar "
                        "shards out/render-XXXXX.tar", choices=("files", "tar")),
        "fsync": Field(False, bool, "fsync every output file (files writer) / every item (tar); off: atomic "
                       "renames only, which survive a killed job but not a power cut"),
    },
}

retire("render", "true_side_within", "render.true_side_from replaced it: how far the photo itself is turned "
       "(degrees) for its views to sample its own side of the head; 15 by default")


class RenderSettings(settings_class("render", SCHEMA["render"], "RenderSettingsFields")):
    """The ``render`` section, typed: generated from SCHEMA (the meaning of each key is there)."""

    @property
    def symmetry_params(self) -> SymmetryParams:
        return SymmetryParams(lo=self.symmetry_lo, hi=self.symmetry_hi, occlusion=self.symmetry_occlusion,
                                occlusion_tol=self.symmetry_occlusion_tol)

