"""avail-torchrl: AVAIL (Autonomy ViA mILestones) on TorchRL.

Xu, Hu et al., "Dexterous Manipulation from Images: Autonomous Real-World RL via
Substep Guidance". The package holds the pieces of the system as reusable TorchRL
components:

- :mod:`avail_torchrl.milestones`: the milestone-set format a user writes by hand.
- :mod:`avail_torchrl.envs`: the simulated tethered-valve tasks.
- :mod:`avail_torchrl.transforms`: VICE reward, task switching, random shift.
- :mod:`avail_torchrl.objectives`: the VICE classifier loss and DroQ.
- :mod:`avail_torchrl.modules`: encoders, per-milestone heads, classifiers.
"""

__version__ = "0.1.0"
