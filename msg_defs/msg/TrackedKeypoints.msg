# The cue key points tracked in one image; published once per processed image.

uint8 STATE_WAITING_FOR_KEYFRAME=0   # the key frame has not arrived yet
uint8 STATE_TRACKING=1
uint8 STATE_LOST=2                   # too few cue points and no surface pose

std_msgs/Header header     # stamp and frame_id of the source image, unchanged
uint8 state
uint32 frame_index         # count of images received by the tracker, from 0
Keypoint2D[] keypoints     # all points of all cues, in case order
float32 processing_time_ms # tracker compute time for this image
# Surface features that agree with the tracker's pose, while the cue alone does not give
# it (or beside a cue that does, with the tracker's surface.beside_every): texture
# features on the model, and beside it (surface.surroundings, triangulated in the model
# frame), flat arrays (cheap to pass, no object per feature).
float32[] feature_pixels   # u0, v0, u1, v1, ... in pixels, as the key points
float32[] feature_points   # x0, y0, z0, ... their model points, model frame, metres
