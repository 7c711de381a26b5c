# Outcome of the 2D-3D registration of one image; published for every image the
# registration stage processed, whether or not a pose was found.
# Convention: pose is T_cam_model (model frame expressed in the camera optical frame),
# metres; it is only meaningful when pose_valid is true.

uint8 STATE_INITIALISING=0   # no key frame or no camera_info yet
uint8 STATE_REGISTERED=1
uint8 STATE_DEGRADED=2       # a pose was found but fewer checks passed
uint8 STATE_LOST=3           # no pose for this image

std_msgs/Header header       # stamp and frame_id of the source image, unchanged
string method                # pnp, silhouette, ...
uint8 state
bool pose_valid
geometry_msgs/Pose pose
float32 confidence           # 0..1
float32 reprojection_error_px  # RMS over inliers (PnP); NaN when not applicable
float32 loss                 # optimiser loss (silhouette); NaN when not applicable
uint16 num_points            # key points received
uint16 num_visible           # key points the tracker reported visible
uint16 num_inliers           # key points kept by RANSAC
uint8 num_solutions          # candidate poses compared (planar ambiguity)
uint8 solution_index         # which candidate won (0 = closest to the previous pose)
float32 solution_margin      # reprojection RMS of the runner-up over the winner's; NaN if one
float32 tracking_time_ms     # tracker compute time, copied from the key points
float32 registration_time_ms # registration compute time
string message               # why the state is not REGISTERED, empty otherwise
uint16 num_features          # surface features received
uint16 num_feature_inliers   # surface features kept by RANSAC
