"""Tools run around the agent (they import it; the agent never imports them)."""
