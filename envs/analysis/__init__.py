"""What a scan is turned into: force profiles along the back, VPI reconstruction, clarity and the Cobb angle."""
