"""Scene maps and posed-image datasets: file formats, loading, validation (imports geometry)."""
