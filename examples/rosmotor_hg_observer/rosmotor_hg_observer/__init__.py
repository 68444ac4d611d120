"""A high-gain velocity observer for rosmotor, as a separate package."""
