"""The default search spaces, one YAML file per domain: what ``mdd-sweep DOMAIN`` searches.

Edit a copy and pass it with ``mdd-sweep --space FILE``. Installed, this folder is the package
data ``mdd.sweeps`` (``mdd.sweep.space.default_space_path``).
"""
