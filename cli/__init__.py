"""The ``texfusion-rt`` command: argument parsing and reporting, no math."""
