"""Demo services: a talker and a listener, to see the bus work."""
