"""Garment mesh reconstruction from one depth image (GarmentNets-style) with test-time fine-tuning, perception_node."""
