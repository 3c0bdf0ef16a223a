content_type_overrides:
  image/png: application/octet-stream
