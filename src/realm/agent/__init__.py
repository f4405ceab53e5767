"""realm.agent."""
