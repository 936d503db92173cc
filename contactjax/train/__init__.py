"""contactjax.train"""
