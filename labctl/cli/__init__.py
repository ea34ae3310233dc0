"""The user-facing layer: the Typer app, thin commands, console, figures and the bench
context (starts the emulator, looks up the calibration)."""
