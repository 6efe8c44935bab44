"""Privileged code: policies and teachers that read env state the agent never sees.

Everything here reads the environment's true pose, its pose graph, BFS distances, goal masks or
per-pose label shares (``env.unwrapped.grid``, ``distances``, ``goal_masks``, ``table.areas``,
``optimal_actions()``). It is for upper bounds, diagnostics and imitation ceilings, never for
training an RL row:

- :class:`OraclePolicy` (:mod:`hiem_sb3.privileged.oracle_policy`): the Oracle row of Table I.
- :mod:`hiem_sb3.privileged.oracles`: the decomposed oracles over HIEM's sub-goal space
  (:class:`~hiem_sb3.privileged.oracles.DecomposedPolicy`, :class:`~hiem_sb3.privileged.oracles.SubgoalMaps`).
- :mod:`hiem_sb3.privileged.imitation`: DAgger into the agents' learned parts with privileged teachers.

The boundary is one-way: this package imports :mod:`hiem_sb3.common`, but nothing under
``hiem_sb3.common``, ``hiem_sb3.hiem``, ``hiem_sb3.dqn`` or ``hiem_sb3.option_critic`` imports this
package (``tests/test_privileged.py`` reads every such module's imports). The submodules load on
demand, so importing :class:`OraclePolicy` does not load the teachers.
"""

from hiem_sb3.privileged.oracle_policy import OraclePolicy

__all__ = ["OraclePolicy"]
