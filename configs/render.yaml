# facesynth render: every image of a manifest rendered to the baked views (a 2D warp per view).
#   facesynth render --config configs/render.yaml --manifest M --landmarks L --tables T --out O
# Every key below is the default. Run options (workers, shards, resume) come from the command
# line: --workers, --num-shards, --shard-index, --overwrite, ...

io:
  manifest: null           # (required) CSV/TSV with a path column, a plain list, or an IJB-A CSV
  root: null               # folder relative manifest paths resolve against; null = the manifest's folder
  landmarks: null          # a `facesynth landmarks` output folder (or one of its .npz), or a folder of .pts
                           # files keyed by path; null = only the manifest's `landmarks` column
  tables: null             # (required) folder of tables from `facesynth bake` (with index.json)
  out: null                # (required) output folder
  preview: 0               # write out/preview.png: input | aligned | each view of the first N items

image:
  max_pixels: 100000000    # refuse larger images (decompression bombs) as too_large
  max_bytes: 1073741824    # refuse larger files as too_large, before reading them
  max_decode_pixels: 16000000  # decode larger photos at 1/2, 1/4 or 1/8 size (landmarks stay full-size)

render:
  targets: near_view       # near_view: poses chosen from the input's |viewing yaw| by near_view below;
                           # or a list of baked poses: yaws [0, 40, 75] or [[yaw, pitch, roll], ...]
  near_view:               # first rule with |input viewing yaw| < max_yaw wins (the paper's code's choice)
    - {max_yaw: 15.0, yaws: all}              # near-frontal input: every baked pose
    - {max_yaw: 40.0, yaws: [40.0, 55.0, 75.0]}
    - {max_yaw: 181.0, yaws: [55.0, 75.0]}
  tilt_levelled: 0.65      # share of the photo's head tilt (its fitted pitch against the view's) the views
                           # level; the rest stays in the face's texture on the level head (1: all, as the
                           # paper; levelling re-poses the face through the generic shape's depth)
  true_side_from: 15.0     # degrees: a photo turned this far or further shows the side of its head (ear, hair, the
                           # neck behind the jaw): its views sample it on the head's true points there; a photo
                           # turned less sees it edge-on and gets the side the bake textured from the frontal
                           # view's band (bake.head_side)
  pitch: all               # tables baked at several pitches (bake.poses [yaw, pitch, 0]): per target yaw
                           # every one (all), the one nearest the photo's own pitch (nearest: the head
                           # turns and keeps its tilt: views nearer the photo, less pose-normalized),
                           # or the one nearest 0 (level)
  shapes: {random: 1}      # generic shapes per pose: all, or {random: k} drawn per item and view,
                           # deterministic in (seed, key, view); the paper trains with one of ten;
                           # or {best: k}: the k shapes whose camera fits the item's landmarks best
                           # (every view; fits every shape, closer identity, less shape variety)
  seed: 0                  # seed of that draw
  context: head+background # head+background: head, neck and background planes; face: face on `background`
  background: [0, 0, 0]    # BGR of pixels with nothing to show (face context; pixels no ray hit)
  interpolation: cubic     # sampling of the input: cubic or linear
  max_input_scale: 1.5     # a photo showing the face at more than this many photo px per view px is first
                           # reduced (area averaging) to one photo px per view px, once for all its views
                           # (point sampling of a finer photo turns grain into speckle, hair and glasses'
                           # edges into steps); null: sampled as it is
  kernel: auto             # auto = facesynth's C kernels where built (fused cubic sampling, pose refinement,
                           # soft symmetry, input preparation, occlusion fill, the crown's layout; see
                           # docs/benchmarks.md); opencv = numpy and OpenCV for all of them (the same views to
                           # within one grey level)
  fill: extend             # points projecting outside the photo: extend (the photo's border carried outward,
                           # smoothed along the border more the farther out: nothing mirrored, no holes), smooth
                           # (mirror fading into a blurred copy: shows a face cut by the frame twice), reflect,
                           # replicate (streaks, the paper's code), constant
  fill_pad: 0.25           # extend/smooth/reflect: pad around the photo, fraction of its longer side
  fill_fade: 0.1           # extend/smooth: distance (same units) over which the border / the mirror fades
                           # into the far field
  fill_value: [127, 127, 127]  # BGR of the constant fill
  black_borders: true      # near-black regions touching the photo's border (the empty wedges of aligned
                           # datasets such as LFW deep-funneled, with their blended edges and tips) count as
                           # outside the photo and are filled
  black_threshold: 10      # near-black: all channels <= this
  symmetry: true           # soft symmetry on frontal targets: self-occluded / foreshortened pixels take their
                           # mirror's colour with a smooth weight; eye regions never
  symmetry_max_yaw: 0.0    # targets with |yaw| <= this get it (e.g. 22 to include the near-frontal view)
  symmetry_lo: 0.0         # cos(normal, direction to the input camera) below lo: fully the mirror's colour
  symmetry_hi: 0.3         # above hi: its own colour; smooth in between
  symmetry_occlusion: true # also mirror pixels hidden behind the face in the photo (depth-buffer test)
  symmetry_occlusion_tol: 15.0  # mm behind the visible surface before a pixel counts as hidden (fully at 2x)
  symmetry_context: true   # frontal views of photos turned > 5 deg: the head, the background beside it and the
                           # face's rim (not the eyes) on the far side take their mirror image (the near side,
                           # seen well), in full from 10 deg, over a band beyond the head widening with the turn
                           # (no second head's edge or cheek contour)
  eye_feather: 3.0         # pixels over which mirroring fades out towards the eye regions
  destreak: false          # head/background pixels the photo sees at a grazing angle (stretched from a thin
                           # strip of it: streaks) fade into a blurred copy of the view; face pixels never
  destreak_sigma: 6.0      # its blur width in pixels (and face_stretch_blur's and contour_blur's)
  face_stretch_blur: null  # e.g. 1.5: face pixels a turned view shows more than 1.5x wider than the photo
                           # (the cheek towards the ear, streaked) fade into a blurred copy, fully at 2x that
  stretch_smooth: 2.0      # views turned >= 35 deg: face pixels shown stretched along the row more than 2x as much
                           # as down the column (the revealed cheek: each photo row a horizontal streak) smoothed
                           # across the rows only, among face pixels, fully at 2x that; null: off
  contour_blur: null       # e.g. 25: views turned >= 39 deg: background pixels within this many px of the head's
                           # outline (the generic head's; just beyond it the photo shows the person's own cheek,
                           # ear or hair) fade into a blurred copy of the view, fully on the nearer half
  jaw_side: auto           # behind the jaw of views turned >= 35 deg (tables of bake.head_side_texture temple):
                           # auto: the jaw's own skin in its shade where the tables carry it (short hair: no
                           # dark lock behind the jaw); skin: the same, refusing tables without it; match: hair
                           # where the photo's colour beside the jaw matches its hair (often fooled by a dark
                           # collar or wall); hair
  hair_reach: auto         # the side of the head of views turned >= 35 deg (tables of head_side_texture temple):
                           # auto: sampled only as far out as the photo's hair beside the temples reaches (short
                           # or flat hair: no wall repeated between the locks), and the crown laid out of the
                           # scalp or hair the photo shows over it (a bald head: no dome of wall; before a wall
                           # darker than the forehead only a bald scalp's long read counts: dark hair stays);
                           # full: to the generic outline, as baked
  beyond_jaw: skin         # views turned >= 35 deg of photos turned less far: face pixels of the revealed cheek whose
                           # photo sample lies beyond the person's jaw line (a narrower face: wall, collar or hair
                           # inside the cheek) take the colour of the jaw's skin in the neck's shade; photo: as it is
  occlusion_fill: true     # views turned >= 40 deg and less far round than the photo, and views turned less of
                           # photos turned >= 15 deg (10 for views >= 20 deg) further round: background pixels
                           # whose photo sample lies behind the head or neck (a second profile line, face or
                           # head edge) sample the photo beyond the head's outline instead, mirrored outwards
  occlusion_grow: 0.05     # the head's silhouette in the photo grows by this fraction of its size
  flip: auto               # auto: mirror photos that show the other side than the baked tables; never
  mirror_back: true        # ... and mirror their views back: the person as they are (their own left and right),
                           # turned the photo's way (yaw, roll negated: yawm40_s03); false: the person's mirror image
  focal: 3.0               # input focal length K^I as a multiple of the photo's longer side (measured on LFW)
  focal_px: null           # input focal length in pixels; overrides focal
  max_pose_error: 0.2      # bad_pose_fit when the landmark reprojection error exceeds this x inter-ocular
  frontalize: false        # inputs with frontalize_min_yaw <= |viewing yaw| < frontalize_max_yaw also get the frontal
                           # view (near_view gives them none), frontalized
  frontalize_min_yaw: 35.0 # a frontal view (a fixed target's too) of an input turned this far or more is frontalized:
                           # the half of the face the photo shows mirrored onto the other half (far eye included),
                           # the head with it (nearer frontal: soft symmetry); its views turned less than 25 degrees
                           # take the mirror on the far side's face rim and head only
  frontalize_max_yaw: 60.0 # turned further, the photo sees the middle of the face edge-on: pale stripes of background
                           # down the nose and forehead of the frontal view, so none is written
  min_pose_confidence: 0.0 # unreliable_landmarks for items whose landmarks' pose confidence is below this (0: off)
  max_unseen: 0.1          # a target view (unless soft symmetry fills it) in which more than this share of the
                           # landmarks it shows are hidden in the photo (the landmarks' per-point visibility) needs
                           # texture the photo does not hold, e.g. a 55-degree view of a full profile; 1: off
  unseen_views: face       # such a view: face = rendered as the face alone on `background` (the head and background
                           # planes beside a face turned back towards the camera show the photo's face a second time);
                           # skip = not written (items whose every target is skipped fail as unseen_face); of a photo
                           # turned frontalize_max_yaw or more, such a view turned 40 degrees or more less than the
                           # photo (a profile's 0, 22 and 40) is never written
  refit_visible: true      # refit the pose on the landmarks the nearest baked view sees
  aligned: true            # also write the in-plane aligned view (similarity to a reference layout)
  aligned_size: null       # its side in pixels; null = the output size
  aligned_scale: 1.0       # zoom of the reference layout (>1: a tighter crop)
  size: null               # output side in pixels after the crop; null = the tables' size (224)
  crop: 1.0                # central fraction of each rendered view kept before resizing
  format: jpg              # jpg or png
  quality: 95              # JPEG quality
  writer: files            # files: out/<subject>/<key>__<view>.jpg; tar: WebDataset shards out/render-XXXXX.tar
  fsync: false             # fsync every output; off: atomic renames only (safe against kills, not power cuts)
