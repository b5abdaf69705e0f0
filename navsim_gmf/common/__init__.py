"""Infrastructure every part of the package shares: errors, config checks, atomic outputs, safe pickles."""
