"""The tables: one module per table (scenes, boxes (and gt_boxes), bank, predictions, refinement,
review), each with its Arrow schema, value rules and key columns, and for the record tables their
builder and reader; :mod:`.common` holds what they share (metadata, schema checks, the rule
machinery) and :mod:`.registry` lists them by name."""
