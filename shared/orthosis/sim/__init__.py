"""The simulated subject wearing the orthosis: physiology, sources of drift, and seeded sensor
sessions."""
