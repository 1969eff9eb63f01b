"""Packaging glue: ships the repo's rigs/ and designs/ folders inside the package.

The rig files and example campaigns are user-facing files at the top of the repository; they
are also what ``tunnelsid demo`` runs, so they install as ``tunnelsid.rigs`` and
``tunnelsid.designs`` (read with importlib.resources). Everything else is in pyproject.toml.
"""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["tunnelsid", "tunnelsid.*"])
    + ["tunnelsid.rigs", "tunnelsid.designs"],
    package_dir={"tunnelsid.rigs": "rigs", "tunnelsid.designs": "designs"},
    package_data={
        "tunnelsid": ["resources/*", "py.typed"],
        "tunnelsid.rigs": ["*.toml", "*.csv", "*.json"],
        "tunnelsid.designs": ["*.toml", "*.csv"],
    },
)
