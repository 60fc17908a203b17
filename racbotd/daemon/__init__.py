"""The asyncio daemon: racbotd as a service (issue 6)."""
