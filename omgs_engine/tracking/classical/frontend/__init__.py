"""The classical monocular frontend, one module per concern; :mod:`.coordinator` holds the class and the per-frame
method, the mixins it is made of hold the steps:

- :mod:`.state`: the working state; frame poses relative to their keyframe
- :mod:`.preprocess`: undistortion and rolling-shutter correction of each image
- :mod:`.tracks`: the KLT track set, new corners, local-map reacquisition
- :mod:`.initialiser`: two-view initialisation and the frames before it
- :mod:`.frame_tracker`: the pose of a frame against the map, and its fallbacks
- :mod:`.keyframes`: the keyframe policy, new points, the public keyframes
- :mod:`.pointmaps`: each keyframe's pointmap (plane sweep + sparse points)
- :mod:`.adjustment`: local and final bundle adjustment
- :mod:`.background`: the worker threads for the keyframe work
- :mod:`.relocaliser`: ORB relocalisation after tracking was lost
- :mod:`.persistence`: ``state_dict`` / ``load_state_dict``
"""

from .coordinator import ClassicalFrontend

__all__ = ["ClassicalFrontend"]
