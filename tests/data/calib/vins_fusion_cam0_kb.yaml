%YAML:1.0
---
model_type: KANNALA_BRANDT
camera_name: camera
image_width: 640
image_height: 512
projection_parameters:
   k2: 1.2e-02
   k3: -3.1e-03
   k4: 4.5e-04
   k5: -2.0e-05
   mu: 2.851e+02
   mv: 2.849e+02
   u0: 3.195e+02
   v0: 2.553e+02
