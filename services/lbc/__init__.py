"""The lower-body controller: body commands -> 15 leg and waist position targets (DESIGN §4b)."""
