# piezoctl: a raster scan, the AFM's reference, on the paper's set-up.
#
# A 90 µm triangle with its two turnarounds smoothed by parabolic blends that
# take 5 % of the period, at 5 and 10 Hz line rates (31.4 and 62.8 rad/s).
# Everything not given here is the paper's set-up (configs/paper.yaml's values).
# Compare it with the lab's PID:
#   piezoctl compare configs/raster-triangle.yaml --controllers emk,observer,proposed,pid

reference:
  shape: triangle
  smoothing_frac: 0.05      # fraction of the period spent in the turnarounds
  trip_um: 90               # µm
  offset_um: 0              # µm
  omega_rad_s: [31.416, 62.832]   # 5 Hz and 10 Hz line rates, rad/s
  duration_s: 5             # s
