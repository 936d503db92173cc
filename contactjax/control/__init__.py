"""contactjax.control"""
