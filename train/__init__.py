"""rgdagger.train stage."""
