"""Robots behind one protocol, and ``foam deploy``'s closed loop on them.

- :mod:`foam.robot.base`: the protocol (``observe``, ``command``, ``home``, ``stop``, the control
  rate, joint limits) and what it hands out;
- :class:`~foam.robot.sim.SimRobot`: any benchmark task (``sim:TASK``);
- :class:`~foam.robot.ur.URRobot` (``pip install 'foam[ur]'``) and
  :class:`~foam.robot.xarm.XArmRobot` (``pip install 'foam[xarm]'``), imported only when chosen;
- :mod:`foam.robot.cameras`: OpenCV and RealSense sources behind one protocol;
- :mod:`foam.robot.safety` and :mod:`foam.robot.deploy`: the safety filter and the loop.

Importing this package loads neither torch nor any robot SDK or camera library.
"""

from foam.robot.base import JointLimits, Observation, Robot, RobotError
from foam.robot.safety import SafetyConfig, SafetyFilter, SafetyStop

__all__ = ["JointLimits", "Observation", "Robot", "RobotError", "SafetyConfig", "SafetyFilter", "SafetyStop"]
