# written by hand: a ROS camera_info file as camera_calibration_parsers lays it out
image_width: 640
image_height: 480
camera_name: ir
camera_matrix:
  rows: 3
  cols: 3
  data: [570.25, 0, 319.75, 0, 571.5, 240.125, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.125, -0.25, 0.001, -0.002, 0.0625]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [570.25, 0, 319.75, 0, 0, 571.5, 240.125, 0, 0, 0, 1, 0]
