"""Per-item orchestration of the render (paper Sec. III-B, IV-B, V-A): `Renderer` holds a
worker's prepared tables and settings; `Renderer.render` turns one photo and its 68 landmarks
into its views: fit the input camera (`camera`), mirror the photo to the baked side
(`source.flip_input`), choose the views (`targets`), prepare the photo once (`source`), warp it
into each view (`warp`), add the in-plane aligned view (`aligned`) and finish them to the
output size."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .. import ibug
from ..errors import ConfigError, ItemError
from ..tables import LookupTable, load_index
from . import camera, context_mirror
from . import input_pose as ip
from .aligned import align_inplane
from .beyond_jaw import JawPhoto
from .camera import Camera
from .destreak import DestreakParams
from .frontalize import frontalize_inplace, frontalizer_kind, prepare_frontalizer
from .hair_reach import HairReach
from .jaw_side import JawChoice
from .outputs import VIEW_ALIGNED
from .prepared import PreparedTable, Warp, prepare_table
from .settings import RenderSettings
from .source import Source, flip_input, prepare_source, reduce_photo, should_flip
from .targets import choose_pitch, choose_shapes, near_view_targets, parse_targets, pose_key, pose_name
from .warp import finish_points, finish_view, render_view


@dataclass
class RenderedView:
    """One output image of an item."""

    view: str                  # output view name, e.g. yaw40_s03 or aligned
    image: np.ndarray          # uint8 (S, S, 3) BGR
    shape: int | None = None
    pose: tuple | None = None  # target (yaw, pitch, roll)
    camera: Camera | None = None
    landmarks: np.ndarray | None = None  # float32 (68, 2) px in `image`; NaN rows: not known
    visible: np.ndarray | None = None    # bool (68,): the point is seen in `image`
    context: str | None = None  # what the view shows: head+background or face; None for the aligned view
    table_pose: tuple | None = None  # the baked pose it was rendered with: `pose`, or `pose` mirrored
    # (yaw and roll negated) for a mirrored input's view mirrored back (render.mirror_back)
    warp_camera: Camera | None = None  # the camera the table was projected with: `camera` (the fit) with
    # the share of the photo's tilt render.tilt_levelled leaves in the face's texture


@dataclass
class ItemRender:
    """All outputs of one item plus what was measured on the way."""

    views: list
    flipped: bool
    camera: Camera              # input camera fitted on the first shape used
    image_size: tuple
    skipped: dict = field(default_factory=dict)  # target view (e.g. yaw55) -> share of its landmarks the photo hides
    face_only: dict = field(default_factory=dict)  # the same, of views rendered face alone (unseen_views: face)
    view_center: tuple = camera.HEAD_CENTER  # the model point the tables' views look at (`Camera.viewing_angles`)
    mirrored_back: bool = False  # flipped, and the views mirrored back (render.mirror_back): they show the photo's side
    input_scale: float = 1.0  # the factor the photo was reduced by before sampling (render.max_input_scale);
    # `camera`, the views' cameras and `image_size` are the reduced photo's


def photo_choices(settings: RenderSettings) -> tuple[JawChoice | None, HairReach | None]:
    """A photo's fresh per-photo choices (`render_view`'s ``jaw_side`` and ``hair_reach``): made on
    its first view that has them, taken by its other views; None where the setting turns one off."""
    return (None if settings.jaw_side == "hair" else JawChoice(settings.jaw_side),
            HairReach() if settings.hair_reach == "auto" else None)


def mirrored_pose(pose: tuple) -> tuple:
    """The (yaw, pitch, roll) a view of `pose` shows once mirrored left-right (degrees)."""
    yaw, pitch, roll = pose
    return (-yaw + 0.0, pitch, -roll + 0.0)  # + 0.0: no -0.0 in names and indexes


def mirror_view(img: np.ndarray, points: np.ndarray, visible: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A view mirrored left-right: the image, its (68, 2) landmarks (x mirrored, rows permuted so
    each index keeps its facial point) and their (68,) visibility, permuted alike."""
    return (cv2.flip(img, 1), ibug.flip_landmarks(points, img.shape[1]),
            np.asarray(visible, bool)[ibug.FLIP_PERMUTATION])


NEAR_VIEW_MARGIN = 6.0  # degrees: see Renderer.render


def sees_own_side(seen_yaw: float, turned_from: float) -> bool:
    """Whether a photo whose camera sees the head turned `seen_yaw` degrees (|viewing yaw|) shows
    the side of its head behind the face (``render.true_side_from``: turned `turned_from` degrees
    or more): its views sample it on its true points, and nothing is borrowed or retouched for it
    (`bake.head_side`: the frontal view's band, repeated, which in a turned photo is its ear and
    the hair beside it, copied several times: a second ear and a flat sling of skin behind the jaw)."""
    return abs(seen_yaw) >= turned_from


class Renderer:
    """Worker-side state: the prepared tables, grouped by pose and shape, and the settings.

    `render(image, landmarks, key)` is the per-item work of the stage (and of the benches).
    """

    def __init__(self, tables: list[LookupTable] | list[PreparedTable], settings: RenderSettings = RenderSettings()):
        self.settings = settings
        self.tables: dict[tuple, dict[int, PreparedTable]] = {}
        # the point the baked views look at: a photo's pose is read as its camera sees that point
        self.view_center = next((_view_center(t) for t in tables if isinstance(t, LookupTable)), camera.HEAD_CENTER)
        # px per mm at that point in the finest view (None: prepared tables only, no photo is reduced)
        self.view_scale = max((camera.px_per_mm(t.K, t.R, t.t, self.view_center) for t in tables if isinstance(t, LookupTable)),
                              default=None)
        # (pose, shape) -> mirror data of the frontalized views of turned inputs (`frontalize`)
        self.frontalizers: dict[tuple, object] = {}
        mirror_tables: dict[tuple, LookupTable] = {}  # frontalizable: kept only until the targets are known
        # (pose, shape) -> (the head+background warp's indices of the pixels whose head side the
        # bake borrowed, their true points): the table's true-side twin is made the first time a
        # photo turned that far needs it
        self._side_points: dict[tuple, tuple] = {}
        self._true_side: dict[tuple, PreparedTable] = {}
        sym_contexts = settings.symmetry
        for t in tables:
            if isinstance(t, LookupTable):
                frontal = _is_frontal((t.yaw, t.pitch, t.roll))
                sym = (sym_contexts and abs(t.yaw) <= settings.symmetry_max_yaw + 1e-6) or \
                    (settings.frontalize and frontal)
                if frontalizer_kind(t.yaw, t.roll):
                    mirror_tables[(pose_key(t.yaw, t.pitch, t.roll), int(t.shape_index))] = t
                contexts = tuple(dict.fromkeys((settings.context, "face" if settings.unseen_views == "face"
                                                else settings.context)))
                side = (t.side_index, t.side_points, t.size[1])
                t = prepare_table(t, contexts=contexts, symmetry=sym, eye_feather=settings.eye_feather,
                                  grazing=(settings.destreak and settings.context == "head+background")
                                  or settings.face_stretch_blur is not None,
                                  occlusion=settings.occlusion_fill and settings.context == "head+background",
                                  contour=(settings.contour_blur, settings.destreak_sigma)
                                  if settings.contour_blur is not None and settings.context == "head+background"
                                  else None,
                                  jaw_side=settings.jaw_side != "hair" and settings.context == "head+background",
                                  hair_reach=settings.hair_reach == "auto" and settings.context == "head+background",
                                  beyond_jaw=settings.beyond_jaw == "skin" and settings.context == "head+background",
                                  row_stretch=settings.stretch_smooth is not None,
                                  context_mirror=settings.symmetry_context and settings.context == "head+background")
                local = _side_in_warp(t, *side)
                if local is not None:
                    self._side_points[(pose_key(t.yaw, t.pitch, t.roll), int(t.shape_index))] = local
            self.tables.setdefault(pose_key(t.yaw, t.pitch, t.roll), {})[t.shape_index] = t
        if not self.tables:
            raise ConfigError("no tables to render with")
        # frontal-most first: the PnP's first fit uses each shape's first table's visibility
        self.poses = sorted(self.tables, key=lambda p: (abs(p[0]), abs(p[1]), abs(p[2]), p))
        self.shapes = sorted({s for d in self.tables.values() for s in d})
        yaws = [p[0] for p in self.poses if p[0] != 0]
        self.baked_side = 0 if not yaws else (1 if min(yaws) > 0 else (-1 if max(yaws) < 0 else 0))
        self.fixed_targets = parse_targets(settings.targets, self.poses)
        wanted = self.frontalized_poses() if mirror_tables else set()
        solid = settings.symmetry_context and settings.context == "head+background"
        self.frontalizers = {k: prepare_frontalizer(t, solid_only=solid,
                                                    rim_only=frontalizer_kind(t.yaw, t.roll) == "rim")
                             for k, t in mirror_tables.items() if k[0] in wanted}
        # per shape: its tables sorted by |yaw| (frontal first) for the PnP visibility masks; the
        # level ones where baked (a tilted table's mask moved the fit of tilted photos' turned views)
        level = [p for p in self.poses if abs(p[1]) < 0.51 and abs(p[2]) < 0.51]
        by_shape: dict[int, list[PreparedTable]] = {}
        for p in self.poses:
            for s, t in self.tables[p].items():
                by_shape.setdefault(s, []).append(t)
        for s in by_shape:
            own = [self.tables[p][s] for p in level if s in self.tables[p]]
            by_shape[s] = own or by_shape[s]
        self.fitter = camera.PoseFitter(by_shape, settings.refit_visible, settings.max_pose_error, settings.kernel)

    @classmethod
    def from_folder(cls, folder: str | os.PathLike, settings: RenderSettings = RenderSettings()) -> Renderer:
        return cls(load_tables(folder), settings)

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for d in self.tables.values() for t in d.values()) + \
            sum(f.nbytes for f in self.frontalizers.values() if f is not None)

    # ----------------------------------------------------------------- pieces

    def intrinsics(self, width: int, height: int, reduced: float = 1.0) -> np.ndarray:
        """K^I of a photo of `width` x `height` px (that size after being `reduced` by that factor:
        an absolute focal length scales with it)."""
        s = self.settings
        return camera.intrinsics(width, height, s.focal, s.focal_px * reduced if s.focal_px else None)

    def reduction(self, cam: Camera) -> float:
        """The factor (<= 1) a photo whose camera is `cam` is reduced by before its views sample
        it (``render.max_input_scale``): 1 unless it shows the head at more than that many photo
        px per view px, else down to one photo px per view px."""
        limit = self.settings.max_input_scale
        if limit is None or not self.view_scale:
            return 1.0
        depth = float(np.asarray(cam.R)[2] @ np.asarray(self.view_center, np.float64) + np.ravel(cam.t)[2])
        ratio = float(cam.K[0, 0]) / max(depth, 1e-9) / self.view_scale
        return 1.0 if ratio <= limit else 1.0 / ratio

    def frontalized_poses(self) -> set[tuple]:
        """The poses some photo gets a frontalized view at: frontal or slightly turned targets
        (`frontalizer_kind`; a fixed list's, a near_view rule's or ``frontalize``'s) of photos
        turned frontalize_min_yaw .. frontalize_max_yaw; none when mirroring is switched off
        (neither ``symmetry`` nor ``frontalize``)."""
        s = self.settings
        if not (s.symmetry or s.frontalize):
            return set()
        pitches = sorted({p[1] for p in self.poses})
        return {p for yaw in np.arange(s.frontalize_min_yaw, s.frontalize_max_yaw, 0.5) for pitch in pitches
                for p in self.targets(float(yaw), pitch) if frontalizer_kind(p[0], p[2])}

    def targets(self, abs_yaw: float, pitch: float = 0.0) -> list[tuple]:
        """Target poses for an input of |yaw| `abs_yaw` and pitch `pitch` (its viewing angles,
        degrees; baked side): per target yaw the baked pitch ``render.pitch`` chooses."""
        rule = self.settings.pitch
        if self.fixed_targets is not None:
            exact = [p for p, is_exact in self.fixed_targets if is_exact]
            chosen = choose_pitch([p for p, is_exact in self.fixed_targets if not is_exact], pitch, rule)
            return list(dict.fromkeys(p for p, _ in self.fixed_targets if p in exact or p in chosen))
        yaws = near_view_targets(abs_yaw, [p[0] for p in self.poses], self.settings.near_view)
        out = choose_pitch([p for p in self.poses if any(abs(p[0] - y) < 0.51 for y in yaws)], pitch, rule)
        if self.settings.frontalize:
            out = ip.frontalize_targets(abs_yaw, out, self.poses, self.settings.frontalize_min_yaw,
                                        self.settings.frontalize_max_yaw)
        return out

    def source(self, image: np.ndarray) -> Source:
        """The input prepared for sampling with the configured fill."""
        s = self.settings
        fill_value = [int(c) for c in s.fill_value]  # whole grey levels (the schema takes any number 0..255)
        return prepare_source(image, s.interpolation, s.fill, s.fill_pad, s.fill_fade, fill_value,
                              s.black_borders, s.black_threshold, kernel=s.kernel)

    # ----------------------------------------------------------------- one item

    def render(self, image: np.ndarray, landmarks: np.ndarray, key: str = "",
               input_pose: ip.InputPose | None = None) -> ItemRender:
        """Render one image.

        Args:
            image: uint8 (H, W, 3) BGR. landmarks: float (68, 2) pixels. key: item key (seeds
                the random shape choice). input_pose: the landmarks stage's pose of the face (the
                points it shows alone are fitted, its yaw picks the side; ``frontalize`` and
                ``min_pose_confidence`` read it).
        Returns:
            ItemRender with the target views (and the aligned view when enabled), finished to
            the output size.
        Raises:
            ItemError ``bad_landmarks`` / ``bad_pose_fit`` / ``unreliable_landmarks``.
        """
        s = self.settings
        ip.check_confidence(input_pose, s.min_pose_confidence)
        lm = np.asarray(landmarks, np.float32)
        if lm.shape != (ibug.N_LANDMARKS, 2) or not np.isfinite(lm[ibug.INNER_FACE]).all():
            raise ItemError("bad_landmarks", f"expected 68 finite (x, y) landmarks, got shape {lm.shape}")
        h, w = image.shape[:2]
        K = self.intrinsics(w, h)
        first_shape = self.shapes[0]
        # the global SQPnP pose (no LM) tells the side and starts each used shape's LM fit; LM
        # refines it only when its |yaw| is near a near_view rule's bound, so the targets are
        # chosen on the refined yaw (SQPnP and LM differ by < 2 deg on 99 % of LFW, 5 at most)
        scale = camera.landmark_scale(lm)  # each fit below normalizes its error by it
        shown = None if input_pose is None else input_pose.visible
        cam0 = self.fitter.frontal(lm, first_shape, K, refine=False, scale=scale, shown=shown)
        reduced = self.reduction(cam0)
        if reduced < 1.0:  # a photo finer than the views: averaged down once, and fitted again at that size
            image, lm = reduce_photo(image, lm, reduced)
            h, w = image.shape[:2]
            K = self.intrinsics(w, h, reduced)
            scale = camera.landmark_scale(lm)
            cam0 = self.fitter.frontal(lm, first_shape, K, refine=False, scale=scale, shown=shown)
        seen0 = abs(self.view_yaw(cam0)) if self.fixed_targets is None else None
        if seen0 is not None and any(abs(seen0 - float(r["max_yaw"])) < NEAR_VIEW_MARGIN for r in s.near_view):
            cam0 = self.fitter.frontal(lm, first_shape, K, scale=scale, shown=shown)
        side = ip.side_yaw(cam0.yaw, input_pose)
        flipped = s.flip == "auto" and should_flip(side, self.baked_side)
        if flipped:
            image, lm = flip_input(image, lm)
            input_pose = input_pose.flipped() if input_pose is not None else None
            shown = None if input_pose is None else input_pose.visible
            scale = camera.landmark_scale(lm)
            guess = camera.mirrored(cam0)  # a close start for each shape's LM fit
        else:
            guess = cam0
        if side * cam0.yaw < 0:  # the PnP turned the face the other way than the pose model: restart
            guess = self.fitter.frontal(lm, first_shape, K, refine=False, scale=scale, shown=shown)
        cams = {}

        def camera_for(shape: int) -> Camera:
            if shape not in cams:
                cams[shape] = self.fitter.fit(lm, shape, K, guess=guess, scale=scale, shown=shown)
            return cams[shape]

        warp_cams = {}

        def warp_camera_for(shape: int, pose: tuple) -> Camera:
            """The fit of `shape`, its tilt against the view's pitch levelled by tilt_levelled only."""
            fit = camera_for(shape)
            key = (shape, pose[1])
            if key not in warp_cams:
                change = (1.0 - s.tilt_levelled) * (pose[1] - fit.viewing_angles(self.view_center)[1])
                warp_cams[key] = fit if abs(change) < 1e-3 else \
                    camera.retilted(fit, change, *self.fitter.fit_points(lm, shape, shown))
            return warp_cams[key]

        src = self.source(image)
        out_size = s.size
        views = []
        sym_params = s.symmetry_params if s.symmetry else None
        streak = DestreakParams(sigma=s.destreak_sigma, context=s.destreak, face_stretch=s.face_stretch_blur) \
            if s.destreak or s.face_stretch_blur is not None else None
        # soft symmetry gives the face a frontal view's photo hides from its mirror: no smoothing there
        streak_sym = DestreakParams(sigma=s.destreak_sigma) if s.destreak else None
        best = None
        skipped, face_only = {}, {}
        if isinstance(s.shapes, dict) and "best" in s.shapes:
            best = best_fitting_shapes(self.shapes, camera_for, s.shapes["best"])
        # the views are chosen by how far round the photo's camera sees the face (its viewing yaw:
        # a baked view looks straight at the head, a photo's camera at an off-centre face does not)
        seen_yaw = abs(self.view_yaw(guess))
        seen_pitch = guess.viewing_angles(self.view_center)[1]
        # a frontal (or slightly turned) view of a photo turned this far is frontalized, whoever
        # asked for it: the far half is smeared with the photo's wall, cheek and the next person
        turned = bool(self.frontalizers) and s.frontalize_min_yaw <= seen_yaw < s.frontalize_max_yaw
        back = flipped and s.mirror_back  # a mirrored photo's views are mirrored back: the person as they are
        jaw, reach = photo_choices(s)  # one choice for all the photo's views
        jaw_photo = JawPhoto(src, lm) if s.beyond_jaw == "skin" else None  # retouched on first use
        sees_side = sees_own_side(seen_yaw, s.true_side_from)  # one answer for all the photo's views
        for pose in self.targets(seen_yaw, seen_pitch):
            pname = pose_name(*pose)  # the table's: the shapes drawn per view do not depend on the mirroring
            shown_pose = mirrored_pose(pose) if back else pose
            view_name = pose_name(*shown_pose)
            by_shape = self.tables[pose]
            chosen = [b for b in best if b in by_shape] if best is not None else \
                choose_shapes(key, pname, sorted(by_shape), s.shapes, s.seed)
            hidden = unseen_share(view_landmarks(pose), shown)  # the pose's, whatever the shape
            for shape in chosen:
                table = self.with_true_side(pose, shape) if sees_side else by_shape[shape]
                front = self.frontalizers.get((pose, shape)) if turned else None
                whole = front is not None and frontalizer_kind(pose[0], pose[2]) == "full"
                if whole:  # a turned input's frontal view: its near half, mirrored
                    use_sym = None
                elif table.symmetry is not None and s.frontalize and _is_frontal(pose):
                    use_sym = s.symmetry_params  # frontalized: soft symmetry even when render.symmetry is off
                elif table.symmetry is not None and abs(pose[0]) <= s.symmetry_max_yaw + 1e-6:
                    use_sym = sym_params
                else:
                    use_sym = None
                context = s.context
                # the mirror fills what the photo hides: frontalize's always, soft symmetry's only for
                # photos turned less than frontalize_max_yaw (beyond, the photo sees the middle of the
                # face edge-on: a pale patch down the nose and over the far eye, the face alone no better)
                filled = whole or (use_sym is not None and seen_yaw < s.frontalize_max_yaw)
                # a profile's views turned far less than it (a 22-degree view of a 70-degree photo)
                # need its far half and the middle it sees edge-on: the face alone is a patch of wall
                # over the nose and far eye, so they are not written either
                turned_back = seen_yaw >= s.frontalize_max_yaw and seen_yaw - abs(pose[0]) >= ip.MAX_TURN_BACK
                if not filled and hidden > s.max_unseen:
                    if s.unseen_views == "skip" or use_sym is not None or turned_back or "face" not in table.warps:
                        skipped[view_name] = round(hidden, 3)
                        break  # so no other shape of this pose is written either
                    context = "face"  # the face alone: no second face on the planes beside it
                    face_only[view_name] = round(hidden, 3)
                fit = camera_for(shape)
                cam = warp_camera_for(shape, pose)
                mirrorable = s.symmetry_context and context == "head+background" and \
                    table.context_mirror is not None and (use_sym is not None or front is not None)
                photo_yaw = self.view_yaw(cam) if s.occlusion_fill or mirrorable else None
                # a frontal view of a photo turned more than 5 degrees: its head's far side and the
                # background beside it mirrored (`context_mirror`), which covers what the fill moves
                mirror_yaw = photo_yaw if mirrorable and context_mirror.mirrors(photo_yaw) else None
                cheek = table.beyond_jaw
                # a photo turned as far as the view shows its own side of the face: nothing to retouch
                jaw_src = jaw_photo.source(cheek.left) if jaw_photo is not None and cheek is not None and \
                    not sees_side and context == "head+background" else None
                img = render_view(src, cam.P, table, context, s.interpolation, s.background,
                                  symmetry=use_sym, cam_center=cam.center, kernel=s.kernel,
                                  destreak_params=streak if use_sym is None else streak_sym,
                                  occlusion_grow=s.occlusion_grow if s.occlusion_fill and mirror_yaw is None else None,
                                  landmarks=lm,
                                  photo_yaw=photo_yaw if s.occlusion_fill else None,
                                  contour_blur=s.contour_blur is not None,
                                  jaw_side=jaw, hair_reach=reach, jaw_source=jaw_src, stretch_smooth=s.stretch_smooth,
                                  context_mirror_yaw=mirror_yaw)
                if front is not None:
                    frontalize_inplace(img, cam.center, front, face_only=context == "face", kernel=s.kernel)
                # the table's landmarks are where this view shows them, whatever the photo
                points = finish_points(table.landmarks2d, table.size, out_size, s.crop)
                img = finish_view(img, out_size, s.crop)
                visible = table.landmarks_visible & np.isfinite(points).all(1)
                if back:
                    img, points, visible = mirror_view(img, points, visible)
                views.append(RenderedView(f"{view_name}_s{shape:02d}", img, shape, shown_pose, fit, points, visible,
                                          context, table_pose=pose, warp_camera=cam))
        if s.aligned:
            size = s.aligned_size or out_size or self._table_side()
            al, A = align_inplane(src, lm, size, s.aligned_scale, s.interpolation, kernel=s.kernel)
            points = (lm.astype(np.float64) @ A[:, :2].T + A[:, 2]).astype(np.float32)
            visible = np.isfinite(points).all(1)
            if flipped:  # the layout is symmetric: un-mirror to align the real, unflipped image
                al, points, visible = mirror_view(al, points, visible)
            views.append(RenderedView(VIEW_ALIGNED, al, landmarks=points, visible=visible))
        if skipped and not views:
            raise ItemError("unseen_face", "every target view needs a part of the face the photo does not show "
                            f"(share of each view's landmarks hidden in the photo: "
                            f"{', '.join(f'{k} {v:.2f}' for k, v in skipped.items())}; render.max_unseen "
                            f"{s.max_unseen})")
        shaped = [v.shape for v in views if v.shape is not None]
        main = camera_for(shaped[0] if shaped else first_shape)  # the fit the index reports
        return ItemRender(views=views, flipped=flipped, mirrored_back=back, camera=main, image_size=(w, h),
                          skipped=skipped,
                          face_only=face_only, view_center=self.view_center, input_scale=reduced)

    def with_true_side(self, pose: tuple, shape: int) -> PreparedTable:
        """The prepared table of (pose, shape) for a photo that sees the side of the head behind
        the face: with the bake's borrowed side pixels on their true points (prepared on first use;
        the table itself when the bake borrowed none)."""
        key = (pose, shape)
        table = self.tables[pose][shape]
        if key not in self._side_points:
            return table
        if key not in self._true_side:
            index, points = self._side_points[key]
            w = table.warps["head+background"]
            U = w.U.copy()
            U.reshape(-1, 3)[index] = points
            self._true_side[key] = replace(table, warps={**table.warps, "head+background": Warp(w.box, U, w.hole)},
                                           jaw_side=None, hair_reach=table.true_side_reach)  # no borrowed
            # side: nothing to choose but the crown's reach
        return self._true_side[key]

    def view_yaw(self, cam: Camera) -> float:
        """The yaw (degrees) at which `cam` sees the head (`Camera.viewing_angles`; R's yaw plus
        the off-axis angle of an off-centre face)."""
        return cam.viewing_yaw(self.view_center)

    def _table_side(self) -> int:
        t = next(iter(next(iter(self.tables.values())).values()))
        return int(t.size[0])


@functools.lru_cache(maxsize=64)
def view_landmarks(pose: tuple) -> np.ndarray:
    """bool (68,): the landmarks a view at `pose` (yaw, pitch, roll) shows, by the same rule
    the landmarks stage records a photo's visibility with (so the two compare like with like)."""
    from ..landmarks.pose import visible_landmarks

    v = visible_landmarks(*pose)
    v.setflags(write=False)
    return v


def unseen_share(view_visible: np.ndarray, shown: np.ndarray | None) -> float:
    """Share of the landmarks a view shows (`view_visible`, bool (68,)) that the photo does not
    show (`shown`, the landmarks' per-point visibility in the photo's frame; None: all shown):
    about 0 while the view turns further than the photo, 0.1 some 10 degrees back towards the
    camera, 0.18 for a 55-degree view of an 80-degree profile."""
    if shown is None:
        return 0.0
    need = np.asarray(view_visible, bool)
    n = int(need.sum())
    return float((need & ~np.asarray(shown, bool)).sum() / n) if n else 0.0


def _side_in_warp(table: PreparedTable, index: np.ndarray | None, points: np.ndarray | None,
                  width: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(int64 (N,) flat indices into `table`'s head+background warp box, float32 (N, 3) points)
    of the bake's borrowed head-side pixels (`index`: flat in the full table of `width` px,
    `points`: their true points), or None when there are none or no such warp."""
    w = table.warps.get("head+background")
    if index is None or points is None or not len(index) or w is None:
        return None
    y, x = np.divmod(np.asarray(index, np.int64), width)
    y0, y1, x0, x1 = w.box
    inside = (y >= y0) & (y < y1) & (x >= x0) & (x < x1)
    return (y[inside] - y0) * (x1 - x0) + (x[inside] - x0), np.asarray(points, np.float32).reshape(-1, 3)[inside]


def _view_center(table: LookupTable) -> tuple:
    """The model point (mm) `table`'s view orbits and looks at (bake.view.center in its meta)."""
    c = (table.meta.get("view") or {}).get("center") if isinstance(table.meta, dict) else None
    return tuple(float(x) for x in c) if c is not None and len(c) == 3 else camera.HEAD_CENTER


def _is_frontal(pose: tuple) -> bool:
    return max(abs(a) for a in pose) < 0.51


def best_fitting_shapes(shapes: list[int], camera_for, k: int) -> list[int]:
    """The `k` shapes whose input camera (`camera_for(shape)`) has the smallest landmark
    reprojection error (ascending index order); shapes the fit refuses are left out, and when
    every fit is refused the last refusal is raised."""
    errors, refused = {}, None
    for sh in shapes:
        try:
            errors[sh] = camera_for(sh).error
        except ItemError as e:
            refused = e
    if not errors and refused is not None:
        raise refused
    return sorted(sorted(errors, key=errors.get)[:k])


def check_tables(folder: str | os.PathLike, settings: RenderSettings) -> None:
    """Raise ConfigError unless `folder` holds tables with every fixed target pose (from its
    index.json when there is one, else by loading the tables)."""
    p = Path(folder)
    if (p / "index.json").exists():
        try:
            entries = load_index(p)
            poses = sorted({pose_key(e["yaw"], e.get("pitch", 0.0), e.get("roll", 0.0)) for e in entries})
        except (KeyError, ValueError, TypeError) as e:
            raise ConfigError(f"io.tables {p}: unreadable index.json ({e})") from None
        missing = [e["file"] for e in entries if not (p / e["file"]).is_file()]
        if missing:
            raise ConfigError(f"io.tables {p}: index.json lists missing tables: {', '.join(missing[:5])}")
        if not poses:
            raise ConfigError(f"io.tables {p}: index.json lists no tables")
        parse_targets(settings.targets, poses)
        if settings.jaw_side == "skin":
            _check_jaw_skin(p, [p / e["file"] for e in entries])
    else:
        tables = load_tables(p)
        Renderer(tables, settings)
        if settings.jaw_side == "skin" and not any(t.side_skin_points is not None for t in tables):
            _check_jaw_skin(p, [])


def _check_jaw_skin(folder: Path, files: list[Path]) -> None:
    """Raise ConfigError unless one of `files` carries the jaw's skin alternative (render.jaw_side skin)."""
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                if "side_skin_points" in z.files:
                    return
        except (OSError, ValueError):
            continue
    raise ConfigError(f"render.jaw_side skin: the tables in {folder} carry no skin alternative behind the jaw "
                      "(baked with bake.head_side_texture other than temple, or by a facesynth before it): "
                      "bake them again, or use jaw_side auto or hair")


def load_tables(folder: str | os.PathLike) -> list[LookupTable]:
    """Every table listed in ``folder/index.json`` (or every ``*.npz`` when there is none)."""
    p = Path(folder)
    if not p.is_dir():
        raise ConfigError(f"io.tables {p}: no such folder (bake tables with `facesynth bake --out {p}`)")
    try:
        files = [p / e["file"] for e in load_index(p)]
    except FileNotFoundError:
        files = sorted(p.glob("*.npz"))
    except (KeyError, ValueError, TypeError) as e:
        raise ConfigError(f"io.tables {p}: unreadable index.json ({e})") from None
    if not files:
        raise ConfigError(f"io.tables {p}: no tables (index.json or *.npz) found")
    out = []
    for f in files:
        try:
            out.append(LookupTable.load(f))
        except (OSError, KeyError, ValueError) as e:
            raise ConfigError(f"io.tables: cannot load table {f} ({e})") from None
    return out


