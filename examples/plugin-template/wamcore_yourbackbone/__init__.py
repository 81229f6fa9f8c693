"""wamcore backbone adapter plugin: yourbackbone."""
