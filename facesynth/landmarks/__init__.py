"""`facesynth landmarks`: face detection, 68-point iBUG landmarks and head pose over a manifest.

Modules (numpy in, numpy out; the stage is a thin layer over them):
- `schema` the config schema and constants; `detectors` the detector chain (``dlib-hog``,
  ``dlib-cnn``, ``blazeface``, ``boxes``, ``file``, ``center-box``) and face selection;
- `models` dlib's models, MediaPipe FaceMesh and BlazeFace, loaded lazily in each worker;
- `facemesh` FaceMesh's 468 points and their mapping to the 68 iBUG points; `blazeface` a face
  box and 6 keypoints (eyes, nose, mouth, ear tragions) that hold on profiles; `prior` a HOG
  yaw estimate (the fallback cue); `pose` pose fits (FaceMesh's 3D points, BlazeFace's
  keypoints, 68 2D points), visibility and the large-pose layout; `gate` which points to write per face, or ``unreliable_landmarks``;
- `landmarker` `FaceLandmarker.find`: the whole chain for one image;
- `stage` the runner stage and writer; `store` the output format and `open_landmarks`.

Coordinates are 0-based pixels of the image as decoded (EXIF orientation applied); boxes are
(x, y, w, h) in the same pixels; poses are degrees in the tables' convention
(`facesynth.render.camera.pose_angles`).
"""

from .detectors import (DetectorSpec, Face, box_of_points, detect_faces, parse_chain,  # noqa: F401
                        select_faces)
from .landmarker import FaceLandmarker, FaceLandmarks, nme  # noqa: F401
from .models import Models, model_paths, predict_landmarks  # noqa: F401
from .pose import Pose  # noqa: F401
from .schema import (DETECTORS, FACE_SEP, N_POINTS, OUTER_EYE_CORNERS, PREDICTORS, SCHEMA,  # noqa: F401
                     SELECT, SHARD_GLOB, LandmarksSettings)
from .stage import LandmarkStage, LandmarkWriter, face_key, run, shard_file  # noqa: F401
from .store import LandmarkStore, open_landmarks, records_to_arrays  # noqa: F401
