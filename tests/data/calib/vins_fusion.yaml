%YAML:1.0

#common parameters
imu: 1
num_of_cam: 1

imu_topic: "/imu0"
image0_topic: "/cam0/image_raw"
output_path: "/tmp/"

cam0_calib: "vins_fusion_cam0_kb.yaml"
image_width: 640
image_height: 512

# Extrinsic parameter between IMU and Camera.
estimate_extrinsic: 0
body_T_cam0: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [0.0, -1.0, 0.0, 0.05,
          1.0, 0.0, 0.0, -0.02,
          0.0, 0.0, 1.0, 0.01,
          0, 0, 0, 1]
