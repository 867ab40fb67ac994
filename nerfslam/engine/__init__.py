"""The run loop, callbacks, loggers and launchers."""
