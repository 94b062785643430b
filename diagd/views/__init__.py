"""What a person looks at: the report's figures, the ``diagd monitor`` view and progress bars.
No bus I/O here: the commands feed them."""
