"""The command-line tools (``python -m mitsuba_plugin <command>``): ``render.py``, ``report.py`` (error against
run time), ``demo.py`` and ``maps.py`` (the generated environment maps). Nothing here is needed to use the
plugins or the numpy API."""
