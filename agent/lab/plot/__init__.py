"""Pictures of trips (`parkagent plot`)."""
