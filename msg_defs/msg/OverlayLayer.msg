# The overlay of one frame as a layer apart from the frame, for a display that lays it
# over the camera's own image itself (overlay-console --layer); the composited overlay
# (overlay/image[/compressed]) is then made only while someone subscribes to it.
# Pixels are the source image's: u right, v down, pixel centres at integers (OpenCV).

std_msgs/Header header       # the source image's header, unchanged
uint32 width                 # the source image's size, pixels
uint32 height
bool drawn                   # the model is drawn (a usable pose, shown)
bool doubtful                # drawn faded: the registration doubts the pose
bool ok                      # false: the display marks the frame (red border)
string text                  # the status line, as the composited overlay shows it

# The fill: an rgba8 image (straight alpha, at a fraction of the source's resolution)
# stretched bilinearly over the box [box_x, box_x + box_width) x
# [box_y, box_y + box_height) of the source image; empty (0 x 0) when not drawn.
uint32 box_x
uint32 box_y
uint32 box_width
uint32 box_height
sensor_msgs/Image fill

# The outlines, back to front, drawn after the fill: outline i is the next
# outline_lengths[i] points (u0, v0, u1, v1, ...) of outline_points, closed if
# outline_closed[i], in outline_colors[i] (RGB 0..1; a is the opacity),
# outline_width_px wide.
float32[] outline_points
uint32[] outline_lengths
bool[] outline_closed
std_msgs/ColorRGBA[] outline_colors
float32 outline_width_px
