"""Streaming use of relnav on a flight computer: IMUs at their own rates, late vision, prediction to now.

Run: python examples/streaming.py
"""

import numpy as np

import relnav
from relnav.lie import angle
from relnav.sim.scenarios import get
from relnav.sim.sensors import SensorConfig

# a simulated flight: 400 Hz UAV IMU, 100 Hz target IMU over a link 50 ms late, vision 30 Hz arriving late
scenario = get("paper-cascade")
sensors = SensorConfig(
    imu_rate=400.0, target_imu_rate=100.0, target_link_delay=0.05, vision_rate=30.0, vision_latency=(0.03, 0.15)
)
data = scenario.__class__(**{**scenario.__dict__, "sensors": sensors, "duration": 30.0}).simulate(seed=1)

obs = relnav.CascadeObserver(max_delay=0.5)  # initialised from the first normal and bearing
events = [(t, 0, k) for k, t in enumerate(data.t)]  # UAV IMU, on time
events += [(t, 1, k) for k, t in enumerate(data.t_T_arrival)]  # target IMU, over the link
events += [(t, 2, k) for k, t in enumerate(data.t_vis_arrival)]  # vision, after processing
for _now, kind, k in sorted(events):  # the arrival order is all that matters
    if kind == 0:
        obs.add_imu_uav(data.t[k], data.omega_B[k], data.a_B[k])
    elif kind == 1:
        obs.add_imu_target(data.t_T[k], data.omega_T[k], data.a_T[k])
    else:
        obs.add_vision(data.t_vis[k], bearing=data.bearing[k], normal=data.normal[k])  # capture time

est = obs.estimate_at(data.t[-1])  # predicted to the newest UAV IMU time
st = obs.status
print(f"horizon {st.t_horizon:.3f} s, valid {st.valid}, fused bearings {st.n_fused_bearing}, rejected {st.rejected}")
print(
    f"attitude error {np.degrees(angle(est.R @ data.R[-1].T)):.3f} deg, "
    f"position error {np.linalg.norm(est.xi - data.xi[-1]):.3f} m"
)
