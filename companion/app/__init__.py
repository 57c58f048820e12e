"""companion.app"""
