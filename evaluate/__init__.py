"""rgdagger.evaluate stage."""
