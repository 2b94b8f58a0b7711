"""The optional parts of the package and the `pip install` that brings each one.

`pip install lerobot_policy_ctvam` is the policy alone (what a LIBERO or SO-101 user needs); the Fetch sims
need the ``[fetch]`` extra and the benchmarks the ``[bench]`` one. Modules of those parts call
`require_extra` before importing them, so a missing extra is named instead of a bare ModuleNotFoundError.
"""

import importlib.util


def require_extra(extra: str, *modules: str) -> None:
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        raise ModuleNotFoundError(
            f"This part of CT-VAM needs {', '.join(missing)}, from the [{extra}] extra: "
            f"pip install 'lerobot_policy_ctvam[{extra}]'"
        )
