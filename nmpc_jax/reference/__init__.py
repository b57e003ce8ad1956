"""Reference generator of section V: gait scheduler, robocentric stepping, state / force refs."""
