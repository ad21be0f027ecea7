"""Shipped collapse-detector weights (.pt) and their metadata (.json); package data."""
