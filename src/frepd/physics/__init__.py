"""Physics model: materials, the Model/State/Control containers and the ModelBuilder."""
