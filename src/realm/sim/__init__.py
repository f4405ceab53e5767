"""realm.sim."""
