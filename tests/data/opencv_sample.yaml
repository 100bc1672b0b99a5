%YAML:1.0
---
calibration_time: "Sat Dec 19 12:00:00 2026"
nr_of_frames: 15
image_width: 640
image_height: 480
board_width: 8
board_height: 6
square_size: 0.05
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 570.25, 0., 319.75, 0., 571.5, 240.125, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ 0.125, -0.25, 0.001, -0.002, 0.0625 ]
avg_reprojection_error: 0.16
