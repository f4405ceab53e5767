"""realm.field."""
