"""kshot_paper: K-shot meta-RL with a contextual SAC critic (reference reproduction).

Importing the package silences MuJoCo's deprecation warnings (otherwise MuJoCo appends them
to a ``MUJOCO_LOG.TXT`` in the current directory) and registers the paper's four benchmarks
with gymnasium under the ``kshot_paper/`` namespace. It also drops the deprecation warnings that
sacred prints on every command: its ``import pkg_resources`` (the lock pins a setuptools that
still has it) and, on Python 3.12, its use of ``pkgutil.find_loader``.
"""

import warnings

warnings.filterwarnings("ignore", message="pkg_resources is deprecated as an API",
                        category=UserWarning)
# and, on Python 3.12, the one its dependency probing gives for pkgutil.find_loader
warnings.filterwarnings("ignore", message="'pkgutil.find_loader' is deprecated",
                        category=DeprecationWarning)

from kshot_paper._mujoco_quiet import silence_mujoco_warnings  # noqa: E402

silence_mujoco_warnings()

__version__ = "0.1.0"

from kshot_paper import envs as _envs  # noqa: E402  (registration needs the silenced MuJoCo)

_envs.register_all()
