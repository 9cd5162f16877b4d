"""The viser web app and the ``heart-tracker`` command line."""
