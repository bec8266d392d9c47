"""Keep MuJoCo's user warnings out of the working directory.

MuJoCo's default warning handler prints the message *and* appends it to ``MUJOCO_LOG.TXT`` in
the current directory. HalfCheetah's model triggers a ``settotalmass`` deprecation warning, so
every notebook run would leave that file behind. We route warnings to Python's ``warnings``
module instead, once per distinct message.
"""

import warnings

import mujoco

_seen: set[str] = set()

# Known and harmless: gymnasium's HalfCheetah/Ant XML uses the deprecated attribute; the masses
# it produces are still the documented ones. Dropped instead of warned about on every make().
KNOWN_HARMLESS = ("'settotalmass' is deprecated",)


def _to_python_warning(message: str) -> None:
    if any(k in message for k in KNOWN_HARMLESS):
        return
    if message not in _seen:
        _seen.add(message)
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def silence_mujoco_warnings() -> None:
    """Install the handler (idempotent)."""
    mujoco.set_mju_user_warning(_to_python_warning)
