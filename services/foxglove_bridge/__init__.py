"""The Foxglove bridge: serves chosen ``orthosis/**`` topics to the Foxglove app over the
Foxglove WebSocket protocol, each channel with the JSON schema its recordings carry; it only
reads the bus."""
