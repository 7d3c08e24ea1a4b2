"""Tools for flying in a real lab: site files, the ground mocap relay, preflight checks and systemd units."""
