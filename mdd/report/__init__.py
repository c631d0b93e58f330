"""Reports: tables and figures built from measured runs."""
