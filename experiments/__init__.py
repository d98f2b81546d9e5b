"""Lines of work that did not ship (see README.md). The product never imports this package."""
