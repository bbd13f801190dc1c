"""The thin viewer: atlas replica, OpenGL renderer, front ends.  Never imports ``flatcloud.server``."""
