"""USB identities of the Kinect v1 family (protocol doc section 1.1)."""
from __future__ import annotations

VID_MICROSOFT = 0x045E

PID_CAMERA = 0x02AE          # Xbox 360 Kinect camera, models 1414 and 1473
PID_CAMERA_K4W = 0x02BF      # Kinect for Windows camera, model 1517
PID_MOTOR = 0x02B0           # 1414 only: tilt, LED, accelerometer
PID_AUDIO = 0x02AD           # 1414 and 1473; on 1473 also motor/LED/accel (with firmware)
PID_AUDIO_K4W = (0x02BE, 0x02C3, 0x02BB)  # as enumerated / SDK-1.8 firmware / beta-SDK firmware
PID_K4W_MOTOR_SHELL = 0x02C2  # listed by lsusb on 1473/K4W; not used
PID_KINECT_V2 = 0x02D9

BCD_1414 = 0x010B            # bcdDevice of the original 1414 camera

CAMERA_PIDS = (PID_CAMERA, PID_CAMERA_K4W)
AUDIO_PIDS = (PID_AUDIO,) + PID_AUDIO_K4W
# Every PID the udev rule must open (docs/udev/51-appfusion-kinect.rules).
ALL_PIDS = (PID_CAMERA, PID_CAMERA_K4W, PID_MOTOR, PID_AUDIO, *PID_AUDIO_K4W, PID_K4W_MOTOR_SHELL)
