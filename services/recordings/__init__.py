"""Recording tools: MCAP reading, repair, import of data sets, inspection."""
