"""Drawing the patient model: the rasterizer, the overlay, and pairing frames with poses."""
