"""Third-party notices printed at import time that do not concern this project's users.

Two imports print a notice on stderr in every run:

- ``gym`` 0.25 (installed by the football extra, and imported by Stable-Baselines3 whenever it is
  present) says that Gym is unmaintained; only gfootball uses it here.
- ``gymnasium_robotics`` 1.4 says that the Adroit hand rewards changed; only its MaMuJoCo is used.

:func:`import_quietly` imports a module with stderr captured and drops exactly the notice the
package itself publishes for the installed version; anything else printed is passed on.

MuJoCo 3.3+ also warns, once per model compiled, that HalfCheetah's XML (Gymnasium's and
gymnasium-robotics') uses the deprecated ``settotalmass`` compiler attribute: forty lines at the
start of a 40-env run. :func:`mujoco_warnings_dropped` drops warnings that contain given texts
while a model is built and passes every other MuJoCo warning on.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import sys
from collections.abc import Callable, Iterator
from types import ModuleType

#: MuJoCo warnings about the benchmark's own assets that a user cannot act on
MUJOCO_ASSET_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def import_quietly(name: str, notice: Callable[[ModuleType], str | None]) -> ModuleType:
    """Import ``name``, dropping the text ``notice(module)`` (one ``print``; nothing if it fails) from what it wrote
    on stderr."""
    if name in sys.modules:
        return sys.modules[name]
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            module = importlib.import_module(name)
    except BaseException:
        sys.stderr.write(captured.getvalue())
        raise
    text = captured.getvalue()
    try:
        known = notice(module)
    except Exception:  # the notice packages changed or are absent: pass on whatever was printed
        known = None
    if known:
        text = text.replace(known + "\n", "", 1)
    sys.stderr.write(text)
    return module


def _gym_notice(module: ModuleType) -> str | None:
    from gym_notices.notices import notices

    return notices.get(getattr(module, "__version__", ""))


def _robotics_notice(module: ModuleType) -> str | None:
    from farama_notifications import notifications

    return (notifications.get("gymnasium_robotics") or {}).get(getattr(module, "__version__", ""))


def quiet_gym() -> None:
    """Import ``gym`` without its notice if it is installed (before Stable-Baselines3 does)."""
    try:
        import_quietly("gym", _gym_notice)
    except ImportError:
        pass


def quiet_robotics() -> None:
    """Import ``gymnasium_robotics`` without its Adroit notice."""
    import_quietly("gymnasium_robotics", _robotics_notice)


@contextlib.contextmanager
def mujoco_warnings_dropped(texts: tuple[str, ...] = MUJOCO_ASSET_WARNINGS) -> Iterator[None]:
    """While inside, MuJoCo warnings (``mju_warning``) containing one of ``texts`` are dropped; the
    others go to the handler that was set before (MuJoCo's own print when there was none: ``WARNING: ...``)."""
    import mujoco

    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if any(text in message for text in texts):
            return
        if previous is not None:
            previous(message)
        else:
            print(f"WARNING: {message}\n", file=sys.stderr, flush=True)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
