"""contactjax.ode"""
