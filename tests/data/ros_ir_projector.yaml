# written by hand: the projector 75 mm to the right of the IR camera (x_p = x_c + t,
# t = (-0.075, 0, 0)), f = 580 px; P = K_p [I | t], so P[0][3] = 580 * -0.075 = -43.5
image_width: 639
image_height: 480
camera_name: projector
camera_matrix:
  rows: 3
  cols: 3
  data: [580, 0, 320, 0, 580, 240, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [580, 0, 320, -43.5, 0, 580, 240, 0, 0, 0, 1, 0]
