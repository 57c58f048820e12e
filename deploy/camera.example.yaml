%YAML 1.2
---
# EXAMPLE camera calibration (OpenCV FileStorage YAML, as cv2.FileStorage / OpenCV's calibration sample write it).
# Values are typical of a 1280x720 sensor behind an ~80 deg HFOV M12 lens; they are NOT your camera.
# Calibrate your own camera at the resolution you fly with (deploy/COMPANION_COMPUTER.md, "Calibration").
# Written with companion.io.calibration.save_opencv_calibration; read by load_opencv_calibration.
# camera_matrix: [fx 0 cx; 0 fy cy; 0 0 1] in pixels; distortion_coefficients: k1 k2 p1 p2 k3 (OpenCV order).
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 763.41999999999996, 0., 641.35000000000002, 0., 762.87,
       358.92000000000002, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.28710000000000002, 0.093399999999999997,
       0.00040999999999999999, -0.00027, -0.0138 ]
