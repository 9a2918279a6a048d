"""MAVLink link of the companion: the only place where NED/FRD meets our frames."""
