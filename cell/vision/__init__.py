"""cell/vision"""
