"""cell/runtime"""
