"""rgdagger.datasets stage."""
