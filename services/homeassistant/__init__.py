"""blepos homeassistant: poses to Home Assistant over MQTT, with MQTT discovery."""
