"""Print the lock (constraints.txt) of the packages installed in this interpreter's environment.

Run by ``make lock`` after ``make extras`` and a passing ``make test``. Every installed
distribution is pinned exactly, except the project itself; local version labels are dropped
(``torch==2.13.0`` matches the ``2.13.0+cpu`` build on disk) and packages installed from a
local wheel (gfootball's cached build) are pinned by version.
"""

from __future__ import annotations

import datetime
import importlib.metadata as md
import platform
import re

SKIP = {"sb3-rpmat", "pip", "setuptools", "wheel"}


def main() -> None:
    pins = {}
    for dist in md.distributions():
        name = re.sub(r"[-_.]+", "-", dist.metadata["Name"]).lower()
        if name not in SKIP:
            pins[name] = dist.version.split("+", 1)[0]
    print("# The exact versions the test suite (quick + slow, extras included) passed with; used by")
    print("# `make install` / `make extras` through PIP_CONSTRAINT. setup.cfg keeps the honest ranges.")
    print(f"# Written by `make lock` on {datetime.date.today()} (Python {platform.python_version()}).")
    print("# `make upgrade-check` reports what the newest allowed versions change.")
    for name in sorted(pins):
        print(f"{name}=={pins[name]}")


if __name__ == "__main__":
    main()
