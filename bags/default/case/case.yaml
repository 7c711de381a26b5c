case_format: 1
units: m
model:
- name: prostate
  mesh: prostate.ply
  color: [0.95, 0.55, 0.25]
  registration_target: true
- name: nvb_left
  mesh: nvb_left.ply
  color: [1.0, 0.9, 0.1]
  registration_target: false
- name: nvb_right
  mesh: nvb_right.ply
  color: [1.0, 0.9, 0.1]
  registration_target: false
- name: seminal_vesicles
  mesh: seminal_vesicles.ply
  color: [0.4, 0.8, 1.0]
  registration_target: false
- name: tumour
  mesh: tumour.ply
  color: [0.9, 0.1, 0.6]
  registration_target: false
keyframe:
  index: 0
  T_cam_model:
  - [0.992926291, 0.084194015, 0.083718262, -0.000252582]
  - [-0.094834634, 0.986631494, 0.132531833, -0.002959894]
  - [-0.071440687, -0.139533732, 0.987636859, 0.099530764]
  - [0.0, 0.0, 0.0, 1.0]
cues:
- name: loop
  points_px:
  - [525.883, 363.804]
  - [556.734, 299.255]
  - [607.928, 262.939]
  - [683.064, 250.218]
  - [716.022, 305.813]
  - [721.845, 359.823]
  - [674.448, 406.021]
  - [588.933, 418.557]
  closed: true
  width_px: 10
