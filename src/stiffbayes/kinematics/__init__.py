"""The robot model: the kinematic chain and what it computes (pipeline stage 1).

``robot`` (the immutable :class:`Robot` pytree, built from DH, modified DH or a chain),
``robots/`` (the built-in robot TOML files and :func:`load_robot`), ``urdf`` (URDF import
through pinocchio), ``transforms`` (rotations, poses), ``chain`` (batched fk, joint frames,
Jacobians; the compiled CPU kernel ``_native``/``_kinematics_cpu``), ``inverse`` (IK, damped
least squares, singular values), ``dexterity`` (the thesis's dexterity maps).
"""

from stiffbayes import _cache

_cache.configure()  # float64 and the compilation cache before anything computes
