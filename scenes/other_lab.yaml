# Another lab, for trying detectors on recordings they were never fitted or tuned on (`simulate --scene
# scenes/other_lab.yaml`): the camera higher and to the side with a narrower lens, warm dim light, two objects of
# clutter on the table, a robot that moves a fifth faster. Every other field as the default scene
# (madri_core/sim/config.py).
name: other_lab
camera_eye: [1.75, 1.0, 1.8]
fov: 54.0
light_color: [1.0, 0.88, 0.72]
ambient: 0.4
diffuse: 0.7
clutter: 2
robot_speed: 1.2
