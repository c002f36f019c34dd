"""Source-format parsers. Each module has ``detect(folder) -> bool`` and ``load(folder) -> SourceScene``."""
