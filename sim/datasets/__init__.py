"""Real data replayed through the estimators: ``mrclam`` (the UTIAS MRCLAM datasets)."""
