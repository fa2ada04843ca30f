"""Test doubles that are faithful at the protocol level, for what cannot run here.

- :mod:`stiffbayes.testing.fake_ur`: a fake UR controller (RTDE, dashboard, script
  port) in its own process, which the real ur_rtde client accepts on 127.0.0.x.
- :mod:`stiffbayes.testing.fake_serial`: a simulated serial displacement sensor on a
  pty pair, read by the real pyserial.
"""
