"""The thesis studies: reproductions of the thesis designs, the basin study, the tuning
procedures, and the in-process runner they use (a controller flying the physics with no
MAVLink) with its continuous-time cross-check (see README.md).

May import ``mavquad`` (not its CLI) and ``sitl``; called by ``mavquad/cli.py``.
"""
