"""The G1 robot layer: what every service and training reads about the robot.

Joint names, index groups, PD gains and the tactile layout are in `common.robot`; this
package holds the rest, built on it:

| module | what |
|---|---|
| `rates.py` | the 200 Hz physics step and the 50 Hz control rate as named constants |
| `cameras.py` | the four camera names and their topics |
| `meshes.py` | finds the packaged G1 MJCF, decimates its visual meshes |
| `hand.py` | `HandParams` and the generated hand's links (`hand_links`, `hand_tips`) |
| `hand_mjcf.py`, `hand_urdf.py` | the hand as MjSpec bodies and as URDF, from the same links |
| `tactile_pads.py` | where the 17 pads of a hand sit, their sensors and sensordata addresses |
| `model.py` | `G1ModelConfig`, `build_spec`, `build_model -> (MjModel, RobotIndex)` |
| `index.py` | `RobotIndex` / `HandIndex`: every address, looked up once by name |
| `lbc_model.py` | `build_lbc_model()`: the G1 with a free base and rigid hands (LBC, training) |

Nothing here imports mujoco at package import; import the module you need.
"""
