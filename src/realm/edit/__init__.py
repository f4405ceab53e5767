"""realm.edit."""
