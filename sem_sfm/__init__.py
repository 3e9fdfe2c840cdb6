"""sem-sfm: Structure-from-Motion for COLMAP built on SEM, the Structured Epipolar Matcher.

Stages are functions (paths in, path out) in one module each: :mod:`sem_sfm.pairs`,
:mod:`sem_sfm.database`, :mod:`sem_sfm.mapping`, :mod:`sem_sfm.sift`, :mod:`sem_sfm.evaluate`;
the network is :mod:`sem_sfm.model`; the command line is :mod:`sem_sfm.cli`.
"""

__version__ = "0.1.0"
