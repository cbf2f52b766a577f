"""The REST API's routers, one per area (``studio.api`` puts them together)."""
