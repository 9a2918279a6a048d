"""Pipeline (one synchronous control cycle), asyncio daemon, supervisor, flight log."""
