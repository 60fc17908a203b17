"""The asyncio daemon: racbotd as a service."""
