"""Robot and sensor backends: the simulated rig (the embedded default) and real ones.

Robot backends share one small interface (DESIGN §10): ``move_joints(q)``,
``actual_q()``, ``tcp_pose()``, ``tcp_wrench()``, ``is_steady()``, ``stop()``,
``close()``. Sensor backends have ``read() -> (m,)`` in SI units.
"""
