%YAML 1.2
---
# Tracking camera (OV7251, 640x480 mono, fisheye ~166 deg diagonal), OpenCV fisheye model
# (cv2.fisheye: equidistant, D = k1..k4), written as cv2.FileStorage writes calibration results.
# The camera description (sewerdrone/cameras.py) reads it: the simulator renders with it and publishes
# it in the tracking CameraInfo; tests and benchmarks use the same.
camera_name: "tracking"
image_width: 640
image_height: 480
distortion_model: "equidistant"
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 273.5, 0., 318.2, 0., 273.9, 241.6, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ -0.0125, 0.0162, -0.0098, 0.0021 ]
# Mounting in base_link (FLU): 90 mm ahead of the centre, 20 mm up, pitched 45 deg down.
mount_xyz_m: [ 0.09, 0.0, 0.02 ]
mount_pitch_down_deg: 45.
