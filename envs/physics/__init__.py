"""What the probe touches and how it is driven: the spine phantom, tissue mechanics, contact, the control stack."""
