"""rgdagger.collect stage."""
