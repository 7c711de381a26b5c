# A texture feature on the patient model, tracked in one image (beside the user's cue).
# Convention: (u, v) pixels as in Keypoint2D; point is in the model frame, metres (the
# feature's 3D point, from the model's depth at the pose of the view it was seeded on).

float32 u
float32 v
geometry_msgs/Point point
