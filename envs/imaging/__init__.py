"""Ultrasound images and their quality: B-mode formation, the spinous-process detector, scorers, labelled datasets."""
