"""The rig's side: robot and sensor backends, the safety layer, the operator (pipeline stage 6).

``bundle`` (:class:`Backends`, load handlers), ``config`` (the ``[hardware]`` table),
``envelope`` (the safety envelope), ``safety`` (pose and motion checks), ``safe_robot``
(:class:`SafeRobot`), ``guard`` (the robot under the safety layer on a real rig),
``prompts`` (operator prompts, arming confirmation), ``drivers`` (plug-ins), ``sim`` (the
simulated rig), ``ur`` (a UR arm through ur_rtde; ``ur_link`` its link, ``ur_pose`` UR
poses and moveJ timing), ``rtde`` (RTDE wire protocol), ``serial_sensor`` (pyserial
instruments).

Robot backends share one small interface (DESIGN §10): ``move_joints(q)``,
``actual_q()``, ``tcp_pose()``, ``tcp_wrench()``, ``is_steady()``, ``stop()``,
``close()``. Sensor backends have ``read() -> (m,)`` in SI units. This stage never
imports the campaign loop: the campaign hands it what it needs.
"""
