"""The mission core: every decision the gateway takes, without I/O (see ``mission``)."""
