"""companion.cli"""
