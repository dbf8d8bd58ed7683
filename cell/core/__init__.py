"""cell/core"""
