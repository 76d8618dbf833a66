"""``facesynth bake``: ray-cast generic 3D heads from fixed target views into lookup tables
(paper Sec. IV-A, IV-C).

- `views`: the target cameras and the angle conventions every table follows;
- `mesh`: mesh utilities (boundaries, hole filling, closest points, PLY);
- `head`: the generic head stitched around each face (soft boundary blending);
- `background`: the back plane through the head and the side plane of turned views;
- `scene`: a shape's assembled scene and the ray casting of one view (`bake_view`);
- `previews`: preview images for a person checking the bake;
- `command`: the command's config schema and `run`.
"""

from .command import DEFAULT_POSES, SCHEMA, bake_config_hash, parse_poses, run, view_from_config
from .previews import contact_sheet, preview_image
from .scene import (LEFT_EYE, RIGHT_EYE, VISIBILITY_TOLERANCE, Scene, bake_view, eye_regions, first_hits,
                    landmark_visibility, scene_from_shape)
from .views import DEFAULT_CENTER, ViewSpec, pose_rotation, target_camera

__all__ = ["DEFAULT_CENTER", "DEFAULT_POSES", "LEFT_EYE", "RIGHT_EYE", "SCHEMA", "VISIBILITY_TOLERANCE", "Scene",
           "ViewSpec", "bake_config_hash", "bake_view", "contact_sheet", "eye_regions", "first_hits",
           "landmark_visibility", "parse_poses", "pose_rotation", "preview_image", "run", "scene_from_shape",
           "target_camera", "view_from_config"]
