# One tracked key point of a registration cue, in pixels of the source image.
# Convention: (u, v) with u to the right and v down, pixel centres at integers (OpenCV).

uint8 STATUS_TRACKED=0     # followed from the previous frame, passed every check
uint8 STATUS_RECOVERED=1   # was lost, found again in this frame
uint8 STATUS_LOST=2        # not visible or not trustworthy in this frame; u, v are a prediction

uint16 cue       # index of the cue in the case file
uint16 index     # index of the point in the cue's points_px
float32 u
float32 v
uint8 status
float32 confidence   # 0..1; 0 for lost points
