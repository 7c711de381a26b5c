# Parameters of every node of the overlay graph (one section per node name).
# overlay-launch passes this file to each node, then a user's --params file, then the
# per-run values (bag, case, method, output, key-frame stamp).
overlay_launch:            # the launcher itself
  ros__parameters:
    restart: on-failure    # restart a node that crashes or is killed (or: never)
    max_restarts: 3        # per node and run; then the run ends with an error
    prefork: true          # fork every node from a server that imported their code once
                           # (false: start each with python -m, a second of imports)

ingest:
  ros__parameters:
    rate: 1.0
    loop: false
    start_offset_s: 0.0
    publish_clock: false
    decode_compressed: true
    frame_id: endoscope_optical_frame

tracker:
  ros__parameters:
    # image_transport: raw or compressed (the frames as the bag holds them: overlay-launch
    # sets it per run; a live graph on a raw camera keeps the default, raw)
    win_size: 21
    max_level: 2
    fb_threshold_px: 0.8
    max_residual_px: 8.0
    min_ncc: 0.75
    recover_radius_px: 16.0
    patch_px: 21
    roi_margin_px: 96
    highpass_px: 9
    support_points: 40
    support_margin_px: 24
    relocate_px: 120
    relocate_ncc: 0.5
    resume_radius_px: 80
    resume_ncc: 0.6
    min_points: 4

registration:
  ros__parameters:
    method: pnp
    frame_id: endoscope_optical_frame
    degraded_rms_px: 1.5   # PnP: above this RMS (or < half the points inliers): DEGRADED
    degraded_iou: 0.6      # silhouette methods: below this IoU: DEGRADED
    max_jump_m: 0.01       # a pose that moved more than this from the previous: DEGRADED
    silhouette:            # methods silhouette (the paper's Adam), lm and hybrid
      grid_px: 64          # render grid, long side, around the cue
      sigma: 0.7           # blur, squared grid pixels (every silhouette method)
      iterations: 2        # LM iterations per frame (lm, hybrid)
      adam_steps: 20       # Adam steps per frame (silhouette)
    pnp:
      ransac_threshold_px: 3.0
      ransac_iterations: 300
      ransac_confidence: 0.999
      min_inliers: 4
      min_points_with_prior: 3
      max_rms_px: 3.0
      ambiguity_ratio: 2.0
      ambiguity_slack_px: 0.5
      continuity_radius_m: 0.03
      distinct_m: 0.002

compositor:
  ros__parameters:
    # image_transport: raw or compressed, as for the tracker (set by overlay-launch)
    jpeg_quality: 80
    result_timeout_s: 0.5
    max_pending_frames: 30 # frames held for their registration result at most (then drawn without)
    min_confidence: 0.3    # below it (or DEGRADED) the model is faded and marked doubtful
    doubtful_alpha: 0.35   # fade of a doubtful pose (1: as a confident one)
    max_lag_s: 0.25        # when more than this behind, jump to the newest posed frame
    style:
      render_scale: 0.35
      fill_alpha_visible: 0.40
      fill_alpha_hidden: 0.22
      outline_px: 2
      dim_alpha: 1.0

recorder:
  ros__parameters:
    # The input image topic is added by the launcher (raw or compressed, as in the bag).
    topics:
      - /endoscope/camera_info
      - /ground_truth/pose
      - /tracking/keypoints
      - /registration/pose
      - /registration/status
      - /overlay/image/compressed
      - /diagnostics
    stop_topic: /overlay/image/compressed
    finish_idle_s: 3.0
