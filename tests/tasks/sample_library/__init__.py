"""A task library of the tests' own, to check that the registry collects a package's SPECs."""
