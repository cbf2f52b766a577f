"""What the session answers a request it refuses: nothing was changed."""


class SessionError(ValueError):
    """A request the session refuses (unknown clip, bad value, wrong state); nothing was changed."""


class ConflictError(SessionError):
    """A request that is valid but not now (e.g. headless stepping while the loop runs)."""
