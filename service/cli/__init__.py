"""The ``bldgctl`` command line."""
