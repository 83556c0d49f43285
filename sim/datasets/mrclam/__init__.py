"""The UTIAS MRCLAM datasets: ``loader`` (files to a ``Dataset``), ``calibration`` (the fitted noise model)
and ``replay`` (through the unicycle cooperative-localization filters, scored on ground truth)."""
