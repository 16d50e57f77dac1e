"""python-can interfaces provided by this project (registered through the ``can.interface`` entry point)."""
