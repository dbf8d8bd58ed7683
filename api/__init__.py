"""The REST API for PLCs and MES (FastAPI)."""
